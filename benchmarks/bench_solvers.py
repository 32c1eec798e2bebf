"""Solver speed and accuracy, with every baseline measured in the same run.

Speed (targets from issue 4): SOGP training on 3,000 frames × 90 inputs ×
53 outputs at capacity 300 in ≤ 2 s, prediction ≥ 100,000 frames/s; next to
the exact GP (scikit-learn) and the bounded least-squares solve.

Accuracy (when ../shared/data exists): ICT actor_A, 30-marker K-means layout,
trained on a synthetic 100 s ROM, tested on the real Live Link Face
performance (conformed to the rig) at 0, 0.1 and 0.5 mm of seeded Gaussian
marker jitter per axis; per-vertex RMS over all 11,248 vertices. Targets for
the best solver: ≤ 0.02, ≤ 0.10, ≤ 0.30 mm.

Run: ``python benchmarks/bench_solvers.py [--quick]`` from the repository root.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
JITTERS_MM = (0.0, 0.1, 0.5)
TARGETS_MM = {0.0: 0.02, 0.1: 0.10, 0.5: 0.30}


def timed(fn, *args, repeat: int = 1, **kw):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn(*args, **kw)
        best = min(best, time.perf_counter() - t)
    return best, out


def ict_setup():
    """Rig, layout, ROM and test curves of the accuracy benchmark (None without the shared data)."""
    if not (SHARED / "README.md").exists():
        return None
    from mocaptools import synth
    from mocaptools.io import read_curves, read_rig
    from mocaptools.layout.kmeans import KMeansLayout

    rig = read_rig(SHARED / "ict-facekit" / "actor_A.glb")
    rom = synth.rom(rig.shape_names, seconds=100.0, fps=30.0, seed=0)
    # the paper's rule (vertex nearest each centroid): the layout docs/measurements.md's solver table was measured on
    layout = KMeansLayout(n_markers=30, random_state=0, representative="centroid").fit(rig, rom).layout_
    test_path = SHARED / "curves" / "livelinkface_performance.csv"
    test = read_curves(test_path).conform(rig.shape_names, source=str(test_path))
    return rig, layout, rom, test


def speed_data(setup):
    """3,000 × 90 inputs (normalised markers) and 53 weights: the ICT setup when present, else a random linear rig."""
    from mocaptools.solve import Normaliser, training_pairs

    if setup is not None:
        rig, layout, rom, _ = setup
        X, Y = training_pairs(rig, layout, rom)
        X, Y = X[:3000], Y[:3000]
        x0, deltas = layout.point_rig(rig)
        return Normaliser.fit(X).transform(X), X, Y, x0, deltas, "ICT actor_A, K-means 30, synthetic ROM"
    rng = np.random.default_rng(0)
    Y = np.clip(rng.normal(0.15, 0.3, size=(3000, 53)), 0, 1)
    deltas = rng.normal(scale=0.004, size=(53, 30, 3))
    x0 = rng.normal(scale=0.05, size=(30, 3))
    X = (Y @ deltas.reshape(53, -1)) + x0.ravel()
    return Normaliser.fit(X).transform(X), X, Y, x0, deltas, "random linear rig (no shared data)"


def scipy_per_frame(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """scipy's ``lsq_linear`` (BVLS) frame by frame, BLAS on one thread as the project's own small solves
    (two OpenBLAS threads are 30× slower on these sizes as soon as another process holds a core)."""
    from scipy.optimize import lsq_linear
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return np.array([lsq_linear(A, row, bounds=(0, 1), method="bvls", tol=1e-12).x for row in b])


def bench_speed(setup) -> None:
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    from mocaptools.solve import BoundedLSQSolver, ExactGPSolver, SOGPRegressor

    Z, X, Y, x0, deltas, what = speed_data(setup)
    print(f"== speed: {Z.shape[0]} frames × {Z.shape[1]} inputs × {Y.shape[1]} outputs ({what})")
    t_sogp, sogp = timed(lambda: SOGPRegressor(capacity=300).fit(Z, Y), repeat=2)
    print(f"SOGP fit, capacity 300:           {t_sogp:7.3f} s   (target ≤ 2 s) "
          f"[{sogp.n_full_updates_} full updates, {sogp.n_deletions_} deletions, |QK−I| {sogp.inverse_error():.1e}]")
    big = np.tile(Z, (34, 1))  # 102,000 frames
    t_pred, _ = timed(sogp.predict, big, repeat=3)
    fps_sogp = big.shape[0] / t_pred
    print(f"SOGP predict:                     {fps_sogp:10.0f} frames/s (target ≥ 100,000)")
    t_std, _ = timed(sogp.predict, big[:20000], return_std=True)
    print(f"SOGP predict with std:            {20000 / t_std:10.0f} frames/s")

    ls = sogp.length_scale_
    kern = ConstantKernel(1.0, "fixed") * RBF(ls, "fixed")
    T = (Y - sogp.linear_.predict(Z)) / sogp.y_scale_
    t_exact, gp_full = timed(lambda: GaussianProcessRegressor(kern, alpha=sogp.noise_, optimizer=None).fit(Z, T))
    t_exact_pred, _ = timed(gp_full.predict, big[:20000])
    print(f"exact GP, all 3,000 frames, fixed kernel: fit {t_exact:7.3f} s ({t_exact / t_sogp:5.2f}× SOGP), "
          f"predict {20000 / t_exact_pred:9.0f} frames/s ({fps_sogp / (20000 / t_exact_pred):5.1f}× slower than SOGP)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t_gp, gp = timed(lambda: ExactGPSolver().fit(Z, Y))
    t_gp_pred, _ = timed(gp.predict, big[:20000])
    print(f"ExactGPSolver (500-frame subsample, ML hyperparameters): fit {t_gp:7.3f} s ({t_gp / t_sogp:5.2f}× SOGP), "
          f"predict {20000 / t_gp_pred:9.0f} frames/s")

    lsq = BoundedLSQSolver.from_basis(x0, deltas)
    noisy = X + np.random.default_rng(0).normal(scale=1e-4, size=X.shape)
    t_lsq, W = timed(lsq.predict, noisy, repeat=2)
    A, b = lsq.A_, noisy - lsq.x0_
    n_ref = 300
    t_ref, ref = timed(lambda: scipy_per_frame(A, b[:n_ref]))
    fps_lsq, fps_ref = X.shape[0] / t_lsq, n_ref / t_ref
    print(f"bounded LSQ, batched pivoting:    {fps_lsq:10.0f} frames/s; scipy lsq_linear per frame {fps_ref:8.0f} frames/s "
          f"({fps_lsq / fps_ref:5.1f}× faster; max |Δw| {np.abs(W[:n_ref] - ref).max():.1e})")
    print(f"SOGP predict vs bounded LSQ:      {fps_sogp / fps_lsq:5.1f}× the frame rate")
    if setup is not None:
        bench_few_markers(setup)


def bench_few_markers(setup, k: int = 10, n_ref: int = 100) -> None:
    """Bounded LSQ with fewer marker coordinates than shapes (3K < L: pivoting alone cycles here), vs scipy."""
    from mocaptools.layout.kmeans import KMeansLayout
    from mocaptools.solve import BoundedLSQSolver

    rig, _, rom, test = setup
    layout = KMeansLayout(n_markers=k, random_state=0, representative="centroid").fit(rig, rom).layout_
    lsq = BoundedLSQSolver.from_basis(*layout.point_rig(rig))
    P = layout.tracks(rig, test.weights).reshape(test.n_frames, -1)
    P = P + np.random.default_rng(0).normal(scale=1e-4, size=P.shape)
    t_lsq, W = timed(lsq.predict, P)
    A, b = lsq.A_, P - lsq.x0_
    t_ref, ref = timed(lambda: scipy_per_frame(A, b[:n_ref]))
    cost = lambda W: ((W @ A.T - b[: len(W)]) ** 2).sum(1)  # noqa: E731
    worse = float((cost(W[:n_ref]) - cost(ref)).max())
    print(f"bounded LSQ, {k} markers ({3 * k} coordinates < {A.shape[1]} shapes), {test.n_frames} frames, 0.1 mm jitter: "
          f"{test.n_frames / t_lsq:8.0f} frames/s; scipy lsq_linear per frame {n_ref / t_ref:6.0f} frames/s "
          f"({t_ref / n_ref * test.n_frames / t_lsq:4.1f}× faster; residual vs scipy's at most {worse:+.1e} m²)")


def bench_accuracy(setup) -> None:
    from mocaptools.solve import train_model

    rig, layout, rom, test = setup
    Dflat = rig.deltas.reshape(rig.n_shapes, -1).astype(np.float64)
    DD = Dflat @ Dflat.T

    def vrms_mm(W):
        dW = test.weights - W
        return 1000 * np.sqrt(np.einsum("nl,lm,nm->", dW, DD, dW) / (dW.shape[0] * rig.n_vertices))

    clean = layout.tracks(rig, test.weights)
    takes = {j: clean + np.random.default_rng(0).normal(scale=j / 1000, size=clean.shape) for j in JITTERS_MM}
    rows = [
        ("lsq (per-frame bounded LSQ)", "lsq", {}, False),
        ("lsq + Tikhonov α=1e-3", "lsq", {"alpha": 1e-3}, False),
        ("lsq + Tikhonov α=1e-2", "lsq", {"alpha": 1e-2}, False),
        ("ridge (ROM)", "ridge", {}, False),
        ("sogp (ROM)", "sogp", {}, False),
        ("sogp, no linear part (ROM)", "sogp", {"linear": False}, False),
        ("gp (ROM, 500-frame subsample)", "gp", {}, False),
        ("ridge (ROM + matching jitter)", "ridge", {}, True),
        ("sogp (ROM + matching jitter)", "sogp", {}, True),
        ("sogp, no linear part (ROM + jitter)", "sogp", {"linear": False}, True),
        ("gp (ROM + matching jitter)", "gp", {}, True),
        ("prior (MAP, ROM prior + take EB)", "prior", {}, False),
    ]
    print(f"\n== accuracy: {rig.name}, {len(layout)}-marker K-means layout, ROM {rom.n_frames} frames, "
          f"test {test.n_frames} frames of livelinkface_performance.csv; per-vertex RMS (mm) over {rig.n_vertices} vertices")
    print(f"{'solver':38s} " + " ".join(f"{j:>8.1f}mm" for j in JITTERS_MM) + "   solve s/take")
    best = {j: (np.inf, "") for j in JITTERS_MM}
    for label, solver, params, matched in rows:
        errs, secs = [], []
        model = None
        for j in JITTERS_MM:
            if matched or model is None:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    model = train_model(rig, layout, rom, solver=solver, params=params, jitter_mm=j if matched else 0.0)
            t, W = timed(model.predict, takes[j])
            errs.append(vrms_mm(W))
            secs.append(t)
            if errs[-1] < best[j][0]:
                best[j] = (errs[-1], label)
        print(f"{label:38s} " + " ".join(f"{e:10.4f}" for e in errs) + f"   {np.mean(secs):6.2f}")
    for j in JITTERS_MM:
        e, who = best[j]
        ok = "meets" if e <= TARGETS_MM[j] else "MISSES"
        print(f"best at {j} mm: {e:.4f} mm by {who} — {ok} the target ≤ {TARGETS_MM[j]} mm")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="speed only")
    args = parser.parse_args()
    setup = ict_setup()
    bench_speed(setup)
    if setup is None:
        print(f"\n(accuracy table skipped: {SHARED} not present)")
    elif not args.quick:
        bench_accuracy(setup)


if __name__ == "__main__":
    main()
