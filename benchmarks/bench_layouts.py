"""Marker layouts on ICT actor_A: K-means speed, and which layout lets a solver recover the face best.

1. K-means (paper §6.1) at K = 30 on a 100 s synthetic ROM: our exact
   reduced-space route (the whole ``KMeansLayout.fit``) next to plain
   scikit-learn KMeans on the raw 3N-long eq. 6 rows (building them included),
   same run, same initial centres, Lloyd for both; once with default settings
   and once with every library limited to one thread. Prints both times, the
   ratio (target >= 40x) and whether the clusters are identical.
2. Accuracy: virtual markers of each layout on the real Live Link Face take
   ``livelinkface_performance.csv`` (conformed to the rig) plus Gaussian
   jitter (0.1 and 0.5 mm per axis), solved by bounded least squares (weights
   in [0, 1]) with a small Tikhonov term; vertex RMS = sqrt(mean over frames
   and the 9,409 face vertices of the squared vertex error), computed on
   ``rig.displacements(W_true - W_est)``. Table for K = 15, 30, 45: the
   paper's K-means (vertex nearest each centroid), K-means with the
   default observability rule ("kmeans-obs"), greedy D-optimal, block-pivoted QR (all >= 10 mm apart
   except K-means, which has no spacing rule, and "qr-free", QR without any
   constraint), then the empirical sets at their own sizes. Targets: greedy
   >= 45 % below K-means at 0.1 mm and >= 30 % at 0.5 mm, markers >= 10 mm apart.

Needs ../shared/data (skips with a message otherwise). Run:
``python benchmarks/bench_layouts.py`` from the repository root.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial.distance import pdist

from _common import SHARED, ict_rig

ROM_SECONDS = 100.0
JITTER_MM = (0.1, 0.5)
#: Tikhonov term of the solve, m² (1 mm²: about 1 % of a marker-set normal matrix's typical diagonal).
ALPHA_M2 = 1e-6
K_VALUES = (15, 30, 45)
EMPIRICAL = ("mpeg4-53", "facerobot35-like", "signcom41-like", "sign3d60-like",
             "man62-like", "man46-like", "man30-like", "man15-like")


def solver_for(x0: np.ndarray, deltas: np.ndarray):
    """Bounded LSQ + a Tikhonov term of :data:`ALPHA_M2` (absolute; the solver's alpha is relative)."""
    from mocaptools.solve.rigaware import BoundedLSQSolver

    A = deltas.reshape(deltas.shape[0], -1).T
    scale = float(np.mean((A * A).sum(0))) or 1.0
    return BoundedLSQSolver.from_basis(x0, deltas, alpha=ALPHA_M2 / scale, bounds=(0.0, 1.0))


def vertex_rms_mm(rig, face: np.ndarray, W_true: np.ndarray, W_est: np.ndarray, chunk: int = 256) -> float:
    sub = rig.subset_vertices(face)
    total = 0.0
    for s in range(0, W_true.shape[0], chunk):
        E = sub.displacements(W_true[s : s + chunk] - W_est[s : s + chunk], dtype=np.float64)
        total += float((E**2).sum())
    return float(np.sqrt(total / (W_true.shape[0] * face.size))) * 1e3


def evaluate(layout, rig, face, W, sigma_mm: float, seed: int) -> float:
    x0, D = layout.point_rig(rig)
    solver = solver_for(x0, D)
    X = layout.tracks(rig, W).reshape(W.shape[0], -1)
    X = X + np.random.default_rng(seed).standard_normal(X.shape) * sigma_mm * 1e-3
    return vertex_rms_mm(rig, face, W, solver.predict(X))


def kmeans_timing(rig, rom) -> None:
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    from mocaptools.layout.kmeans import KMeansLayout, trajectory_matrix

    KMeansLayout(30, random_state=0, representative="centroid").fit(rig, rom)  # warm-up (imports, BLAS threads)
    for threads in (None, 1):
        with threadpool_limits(threads):
            times = []
            for _ in range(3):
                t = time.perf_counter()
                est = KMeansLayout(30, random_state=0, representative="centroid").fit(rig, rom)
                times.append(time.perf_counter() - t)
            ours = min(times)
            t = time.perf_counter()
            X = trajectory_matrix(rig, rom, est.candidates_)
            km = KMeans(est.n_clusters_, init=X[est.init_indices_], n_init=1, algorithm="lloyd",
                        max_iter=est.max_iter, tol=est.tol).fit(X)
            plain = time.perf_counter() - t
        same = np.array_equal(km.labels_, est.labels_)
        where = ("default settings (KMeansLayout fits with n_threads=1, its default; sklearn on the raw "
                 "rows uses the BLAS/OpenMP default threads)" if threads is None else "everything limited to 1 thread")
        print(f"K-means K=30 on {est.candidates_.size:,} moving face vertices, ROM {rom.n_frames} frames "
              f"({ROM_SECONDS:g} s), Lloyd, same initial centres, {where}:")
        print(f"  ours (fit: candidates, exact {est.features_.shape[1]}-dim features, Lloyd, marker choice)"
              f"  {ours:8.3f} s   ({est.n_iter_} iterations)")
        print(f"  plain sklearn (build the raw {X.shape[1]:,}-long rows, Lloyd)        {plain:8.3f} s   "
              f"({km.n_iter_} iterations)")
        print(f"  speed-up {plain / ours:6.1f}x (target >= 40x: {'PASS' if plain / ours >= 40 else 'FAIL'})   "
              f"identical clusters: {same} ({int((km.labels_ != est.labels_).sum())} of {km.labels_.size} "
              f"labels differ); inertia {est.inertia_:.9e} vs {km.inertia_:.9e}")
        del X


def main() -> None:
    rig = ict_rig("actor_A")
    perf_path = SHARED / "curves" / "livelinkface_performance.csv"
    if rig is None or not perf_path.exists():
        print(f"skipped: real data not present at {SHARED}")
        return
    from mocaptools.io import read_curves
    from mocaptools.layout.empirical import place
    from mocaptools.layout.greedy import GreedyLayout, QRLayout
    from mocaptools.layout.kmeans import KMeansLayout
    from mocaptools.synth import rom as synth_rom

    rom = synth_rom(rig.shape_names, seconds=ROM_SECONDS, fps=30.0, seed=0)
    take = read_curves(perf_path).conform(rig.shape_names, source=str(perf_path))
    W = take.weights
    face = rig.regions["face"]
    kmeans_timing(rig, rom)

    print(f"\naccuracy on {perf_path.name} ({W.shape[0]} frames), solver: BoundedLSQSolver, "
          f"alpha = {ALPHA_M2:g} m^2, vertex RMS over {face.size:,} face vertices, mm")
    header = f"{'K':>3} {'method':<18} {'min gap mm':>10} " + " ".join(
        f"{f'{s:g} mm jitter':>13} {'vs kmeans':>9}" for s in JITTER_MM)
    print(header)
    methods = {
        "kmeans": lambda k: KMeansLayout(k, random_state=0, representative="centroid").fit(rig, rom),
        "kmeans-obs": lambda k: KMeansLayout(k, random_state=0).fit(rig, rom),
        "greedy": lambda k: GreedyLayout(k).fit(rig, rom),
        "qr": lambda k: QRLayout(k).fit(rig, rom),
        "qr-free": lambda k: QRLayout(k, min_spacing_mm=None, exclude=()).fit(rig, rom),
    }
    checks = []
    for k in K_VALUES:
        base: dict[float, float] = {}
        for name, make in methods.items():
            t = time.perf_counter()
            layout = make(k).layout_
            fit_s = time.perf_counter() - t
            gap = pdist(layout.positions(rig)).min() * 1e3
            cells = []
            for j, s in enumerate(JITTER_MM):
                err = evaluate(layout, rig, face, W, s, seed=1000 * k + j)
                if name == "kmeans":
                    base[s] = err
                    cells.append(f"{err:13.3f} {'':>9}")
                else:
                    cells.append(f"{err:13.3f} {100 * (1 - err / base[s]):8.0f}%")
                if name == "greedy":
                    checks.append((k, s, err, base[s], gap))
            print(f"{k:>3} {name:<18} {gap:10.1f} " + " ".join(cells) + f"   (fit {fit_s:.2f} s)")
    print("\nempirical sets (their own sizes)")
    for name in EMPIRICAL:
        layout = place(name, rig)
        gap = pdist(layout.positions(rig)).min() * 1e3
        cells = [f"{evaluate(layout, rig, face, W, s, seed=7 + j):13.3f}" for j, s in enumerate(JITTER_MM)]
        print(f"{len(layout):>3} {name:<18} {gap:10.1f} " + " ".join(f"{c} {'':>9}" for c in cells))
    print("\nacceptance (K = 30): greedy vs K-means")
    for k, s, err, ref, gap in checks:
        if k != 30:
            continue
        target = 45 if s == JITTER_MM[0] else 30
        gain = 100 * (1 - err / ref)
        print(f"  jitter {s:g} mm: greedy {err:.3f} mm vs K-means {ref:.3f} mm: {gain:.0f}% lower "
              f"(target >= {target}%): {'PASS' if gain >= target else 'FAIL'}; closest markers {gap:.1f} mm "
              f"({'PASS' if gap >= 10 - 1e-9 else 'FAIL'} >= 10 mm)")


if __name__ == "__main__":
    main()
