"""Sessions with rig-aware models: misplaced markers relocated from a neutral stretch (``solve --neutral-frames``),
layouts without head markers stabilised on the markers the rig moves least, and chunks solved by worker processes."""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time

import numpy as np
import pytest

from mocaptools.simulate import HeadMotion, Jitter, Misplacement, simulate
from mocaptools.session import SessionModel, SessionOptions, convert
from mocaptools.curves import Curves
from mocaptools.errors import SolveError
from mocaptools.evaluate import vertex_rms_mm
from mocaptools.session import stream
from mocaptools.layout.empirical import place
from mocaptools.solve.model import train_model
from solve_helpers import rom, take


@pytest.fixture(scope="module")
def setup(sample_rig):
    layout = place("facerobot35-like", sample_rig)
    rest = np.zeros((60, sample_rig.n_shapes))
    act = take(sample_rig, 6.0, seed=9).weights
    curves = Curves(np.vstack([rest, act]), sample_rig.shape_names, 30.0)
    captured, truth = simulate(sample_rig, layout, curves, noise=[Misplacement(2.0), Jitter(0.05), HeadMotion(3, 5)],
                               seed=7)
    return layout, captured, truth


def test_relocation_solves_with_the_deltas_where_the_markers_are(sample_rig, setup):
    layout, captured, truth = setup
    model = train_model(sample_rig, layout, rom(sample_rig, 20.0), solver="prior")
    session_model = SessionModel.from_model(model, sample_rig)
    offsets_only = convert(captured, SessionModel.from_rig(sample_rig, layout, session_model.predict),
                           options=SessionOptions(neutral_frames=60))
    relocated = convert(captured, session_model, options=SessionOptions(neutral_frames=60))
    W = truth.curves.weights
    placed = train_model(sample_rig, truth.events["placed_layout"], rom(sample_rig, 20.0), solver="prior")
    oracle = convert(captured, SessionModel.from_model(placed, sample_rig))
    e_off, e_rel, e_oracle = (vertex_rms_mm(sample_rig, W, s.curves.weights) for s in (offsets_only, relocated, oracle))
    assert e_rel < 0.7 * e_off
    assert e_rel < 1.6 * e_oracle
    assert relocated.report["residual_mm"]["median"] < offsets_only.report["residual_mm"]["median"]


def test_relocation_moves_skin_markers_onto_their_true_skin_point(sample_rig, setup):
    layout, _, truth = setup
    model = train_model(sample_rig, layout, rom(sample_rig, 20.0), solver="lsq")
    base = SessionModel.from_model(model, sample_rig)
    true_pos = truth.events["placed_layout"].positions(sample_rig)
    moved = base.relocated(true_pos - base.input_neutral)
    _, D_true = truth.events["placed_layout"].point_rig(sample_rig)
    skin = base.skin
    err = np.abs(moved.input_deltas[:, skin] - D_true[:, skin]).max()
    assert err < 0.05 * np.abs(D_true[:, skin] - base.input_deltas[:, skin]).max()
    assert base.relocated(np.zeros_like(base.neutral)) is base
    learned = train_model(sample_rig, layout, rom(sample_rig, 20.0), solver="ridge")
    plain = SessionModel.from_model(learned, sample_rig)
    assert plain.relocated(true_pos - plain.input_neutral) is plain  # a learned map cannot be re-based


def test_a_layout_without_head_markers_solves_as_well_as_predict(sample_rig):
    """K-means/greedy layouts have no stabilisation marker: a robust fit on every marker locked onto the jaw
    (greedy 30 on ICT: 0.59 mm through solve against 0.035 mm through predict)."""
    from mocaptools.layout import vertex_markers

    rig = sample_rig
    D = np.linalg.norm(rig.deltas.astype(np.float64), axis=-1).max(0)
    rng = np.random.default_rng(3)
    layout = vertex_markers(rig, rng.choice(np.flatnonzero(D > 2e-3), 24, replace=False), name="moving")
    assert not layout.stabilisation.any()
    model = train_model(rig, layout, rom(rig, 20.0), solver="prior")
    curves = take(rig, 8.0, seed=5)
    still, truth = simulate(rig, layout, curves, noise=[Jitter(0.05)], seed=2)
    moving, truth_m = simulate(rig, layout, curves, noise=[Jitter(0.05), HeadMotion(5, 10)], seed=2)
    W = truth.curves.weights
    direct = vertex_rms_mm(rig, W, model.predict(still))
    sm = SessionModel.from_model(model, rig)
    assert sm.quiet.sum() == 8 and not (sm.quiet & ~sm.skin).any()
    for captured in (still, moving):
        solved = convert(captured, sm)
        assert solved.report["stabilisation"]["markers"] == 8
        assert vertex_rms_mm(rig, W, solved.curves.weights) < 1.3 * direct


def test_neutral_offsets_are_each_markers_own(sample_rig, setup):
    """The neutral frames' head pose comes from misplaced markers too: the offsets must not carry its tilt."""
    from mocaptools.pose import weighted_kabsch
    from mocaptools.session import neutral_offsets

    layout, captured, truth = setup
    sm = SessionModel.from_model(train_model(sample_rig, layout, rom(sample_rig, 20.0), solver="lsq"), sample_rig)
    off = neutral_offsets(captured.positions[:60], sm, sm.stable, SessionOptions(), captured.rate)
    true = truth.events["placed_layout"].positions(sample_rig) - sm.neutral
    R, t, _ = weighted_kabsch(sm.neutral, (sm.neutral + true)[None], np.ones((1, len(true))))
    own = np.matmul(sm.neutral + true - t[0], R[0]) - sm.neutral
    err = np.linalg.norm(off - own, axis=1)
    assert np.median(err) < 0.05 * np.median(np.linalg.norm(own, axis=1))  # 0.11 of it with the tilt left in


def test_learned_models_are_not_pulled_by_the_rig_aware_steps(sample_rig):
    """The robust reweighting and the pose refit trust the solved face: for a learned map (rougher than the
    rig fit) they made SOGP on ICT 2x worse through solve than through predict; they are off for it."""
    from mocaptools.layout import vertex_markers

    rig = sample_rig
    D = np.linalg.norm(rig.deltas.astype(np.float64), axis=-1).max(0)
    layout = vertex_markers(rig, np.random.default_rng(4).choice(np.flatnonzero(D > 2e-3), 24, replace=False))
    model = train_model(rig, layout, rom(rig, 20.0), solver="ridge")
    captured, truth = simulate(rig, layout, take(rig, 8.0, seed=6), noise=[Jitter(0.1)], seed=3)
    sm = SessionModel.from_model(model, rig)
    assert sm.meta["rig_aware"] is False and sm.relocate is None
    W = truth.curves.weights
    direct = vertex_rms_mm(rig, W, model.predict(captured))
    assert vertex_rms_mm(rig, W, convert(captured, sm).curves.weights) < 1.15 * direct


def test_the_fast_solve_passes_its_tolerance_to_solvers_that_take_one(sample_rig, setup):
    """A chunk's last solve (``steps.FINAL_TOL``, no pivoting step) runs the solver at that tolerance; a solver
    whose ``solve`` takes no ``tol`` is still a fast solver, at its own."""
    import types

    from mocaptools.session.model import _fast_predict
    from mocaptools.session.steps import FINAL_TOL

    layout, _, truth = setup
    model = train_model(sample_rig, layout, rom(sample_rig, 20.0), solver="prior")
    sm = SessionModel.from_model(model, sample_rig)
    P = truth.clean[:200] + np.random.default_rng(0).normal(scale=5e-5, size=truth.clean[:200].shape)
    X = model.transform(P)
    want = np.clip(model.solver.solve(X, polish=False, tol=FINAL_TOL).weights, 0.0, 1.0)
    got = sm.fast(P, None, False, FINAL_TOL)[0]
    np.testing.assert_array_equal(got, want)
    quick = sm.fast(P, None, False)[0]  # the solver's own default without the polish (QUICK_TOL)
    assert not np.array_equal(quick, got)
    exact = sm.fast(P, None, True)[0]
    assert np.abs(got - exact).max() < 5e-3

    calls = []

    class NoTol:
        def solve(self, X, *, W0=None, polish=True):
            calls.append(polish)
            return types.SimpleNamespace(weights=np.zeros((X.shape[0], 2)))

    fast = _fast_predict(types.SimpleNamespace(solver=NoTol(), transform=lambda P: P.reshape(len(P), -1)))
    assert fast(np.zeros((3, 4, 3)), None, False, FINAL_TOL)[0].shape == (3, 2) and calls == [False]


def _same_session(a, b) -> None:
    assert a.curves.weights.tobytes() == b.curves.weights.tobytes()
    assert a.head.rotations.tobytes() == b.head.rotations.tobytes()
    assert a.head.translations.tobytes() == b.head.translations.tobytes()
    assert a.flags.tobytes() == b.flags.tobytes()
    assert a.report == b.report


@pytest.mark.parametrize("solver", ["prior", "lsq"])
def test_worker_processes_give_the_same_bytes_as_one_process(sample_rig, setup, solver):
    """Chunks are independent once the neutral offsets are known: solved by forked workers, in any number, the
    session is the same, byte for byte, and progress still counts the chunks in order."""
    layout, captured, _ = setup
    sm = SessionModel.from_model(train_model(sample_rig, layout, rom(sample_rig, 20.0), solver=solver), sample_rig)
    runs = {}
    for workers in (1, 2, 3):
        seen = []
        opts = SessionOptions(neutral_frames=60, chunk_frames=64, workers=workers)
        runs[workers] = convert(captured, sm, options=opts, progress=lambda d, t: seen.append(d))
        assert seen == sorted(seen) and seen[-1] == captured.n_frames and len(seen) == -(-captured.n_frames // 64)
    _same_session(runs[1], runs[2])
    _same_session(runs[1], runs[3])


def test_a_worker_error_reaches_the_caller_as_it_was_raised(sample_rig, setup):
    """A model that fails in a worker fails the conversion with its own error; a worker that dies, with one line."""
    layout, captured, _ = setup

    def fails(P):
        raise SolveError("the model cannot solve this chunk")

    def dies(P):
        os._exit(3)  # a worker killed (out of memory, say): called in the workers only, every chunk goes to them

    with pytest.raises(SolveError, match="cannot solve this chunk"):
        convert(captured, SessionModel.from_rig(sample_rig, layout, fails), options=SessionOptions(chunk_frames=64, workers=2))
    assert stream._SHARED is None  # nothing of the conversion is left behind
    with pytest.raises(SolveError, match="a worker process died"):
        convert(captured, SessionModel.from_rig(sample_rig, layout, dies), options=SessionOptions(chunk_frames=64, workers=2))
    assert stream._pool(2, 64, 64) == (None, 1)  # one chunk: solved in this process
    with pytest.MonkeyPatch.context() as mp:  # no semaphores for a pool (a container without /dev/shm)
        mp.setattr(stream, "ProcessPoolExecutor", lambda *a, **k: (_ for _ in ()).throw(OSError(38, "sem_open")))
        assert stream._pool(2, 640, 64) == (None, 1)
        rest = SessionModel.from_rig(sample_rig, layout, lambda P: np.zeros((len(P), sample_rig.n_shapes)))
        session = convert(captured, rest, options=SessionOptions(chunk_frames=64, workers=2, force=True))
        assert session.curves.n_frames == captured.n_frames
    pool, n = stream._pool(None, 640, 64)
    assert n == min(len(os.sched_getaffinity(0)), stream.MAX_WORKERS) or pool is None
    if pool is not None:
        pool.shutdown()


def test_ctrl_c_ends_the_conversion_once_the_chunks_being_solved_are(sample_rig, setup):
    layout, captured, _ = setup
    sm = SessionModel.from_model(train_model(sample_rig, layout, rom(sample_rig, 20.0), solver="lsq"), sample_rig)

    def interrupt(done, total):
        raise KeyboardInterrupt  # Ctrl-C between two chunks

    slept = set()

    def slow(P):
        if os.getpid() not in slept:  # each worker busy with its first chunk when Ctrl-C reaches this process
            slept.add(os.getpid())
            time.sleep(3.0)
        return sm.predict(P)

    with pytest.raises(KeyboardInterrupt):
        convert(captured, sm, options=SessionOptions(chunk_frames=64, workers=2), progress=interrupt)
    assert not multiprocessing.active_children()
    # Ctrl-C as an interactive Python gets it: a test run started in the background of a shell inherits SIGINT
    # ignored, and Python then installs no handler (the signal would be lost: "DID NOT RAISE")
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGINT)).start()
        t = time.perf_counter()
        with pytest.raises(KeyboardInterrupt):  # the two chunks being solved are finished (3 s), nothing waits after
            convert(captured, SessionModel.from_rig(sample_rig, layout, slow),
                    options=SessionOptions(chunk_frames=64, workers=2))
    finally:
        signal.signal(signal.SIGINT, previous)
    assert time.perf_counter() - t < 6.0 and not multiprocessing.active_children()
