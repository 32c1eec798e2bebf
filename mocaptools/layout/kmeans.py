"""The paper's K-means layout (§6.1, eq. 6), exact and fast.

Observations are the trajectories of the moving vertices over a
range-of-motion (ROM) take, each coordinate centred and divided by its
standard deviation over the ROM; one marker per cluster, on the vertex
nearest the centroid.

Why it is fast without changing the answer: on a linear rig the trajectory of
coordinate ``c`` of vertex ``p`` is ``x0 + W(t)·D_pc``, so its centred version
is ``Wc D_pc`` with ``Wc`` the centred (N, L) weight matrix. With the thin QR
``Wc = Q R`` the normalised row is ``Q (R D_pc) √N / ‖R D_pc‖`` and, ``Q``
having orthonormal columns, distances and centroids between rows are those of
the L-vectors ``R D_pc √N / ‖R D_pc‖`` (any R with ``RᵀR = WcᵀWc`` will do:
it is taken from the small L × L Gram matrix). K-means therefore runs in 3L
dimensions instead of 3N (159 instead of 9,000 for a 100 s ROM on a 53-shape
rig) and returns the clusters of K-means on the raw rows for the same initial
centres, up to float rounding. Tracks that do not come from a linear rig go
through :meth:`KMeansLayout.fit_tracks`, which uses the (optionally truncated)
SVD of each coordinate's trajectory matrix the same way.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from ..sklearn_api import BaseEstimator
from sklearn.cluster import KMeans, kmeans_plusplus
from threadpoolctl import threadpool_limits

from ..errors import LayoutError
from ..linalg import thin_svd
from ..params import COUNT, NON_NEGATIVE, NON_NEGATIVE_INT, POSITIVE, RANDOM_STATE, StrOptions
from .constraints import (
    DEFAULT_SPACING_MM,
    Picker,
    candidate_vertices,
    COMMON_CONSTRAINTS,
    describe_candidates,
    marker_names,
    stabilisation_markers,
    validate,
)
from .core import Layout, Marker, vertex_triangles
from .geometry import mirror_frame

#: A coordinate whose standard deviation over the ROM is below this (metres, 1 µm) counts as still:
#: its eq. 6 row is zero instead of float rounding noise blown up to unit variance.
STILL_STD = 1e-6
#: How a cluster's marker vertex is chosen among its members (``representative``).
REPRESENTATIVES = ("observability", "centroid")

Progress = Callable[[str, int, int], None]


def as_rig_list(rigs: Any) -> list[Any]:
    """One rig or a sequence of rigs → a non-empty list with one topology."""
    out = list(rigs) if isinstance(rigs, (list, tuple)) else [rigs]
    if not out:
        raise LayoutError("no rig given")
    first = out[0]
    for r in out[1:]:
        if r.n_vertices != first.n_vertices or not np.array_equal(r.triangles, first.triangles):
            raise LayoutError(
                f"rigs {first.name!r} and {r.name!r} do not share one topology "
                f"({first.n_vertices} vs {r.n_vertices} vertices): concatenated ROMs need the same mesh"
            )
    return out


def rom_weights(rigs: Sequence[Any], roms: Any) -> list[np.ndarray]:
    """Each rig's ROM weights (N, L) in the rig's shape order (:meth:`Curves.conform`)."""
    roms = list(roms) if isinstance(roms, (list, tuple)) else [roms]
    if len(roms) != len(rigs):
        raise LayoutError(f"{len(rigs)} rigs but {len(roms)} ROM takes: give one ROM per rig")
    out = []
    for rig, rom in zip(rigs, roms):
        if isinstance(rom, np.ndarray):
            W = np.asarray(rom, dtype=np.float64)
            if W.ndim != 2 or W.shape[1] != rig.n_shapes:
                raise LayoutError(f"ROM weights for rig {rig.name!r} must be (n_frames, {rig.n_shapes}), got {W.shape}")
        else:
            source = str(rom.meta.get("source", "ROM curves"))
            W = rom.conform(rig.shape_names, source=source).weights
        if W.shape[0] < 2:
            raise LayoutError(f"the ROM for rig {rig.name!r} has {W.shape[0]} frame(s): a trajectory needs at least 2")
        out.append(W)
    return out


def rig_features(rig, weights: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Exact low-dimensional images (n, 3r) of the eq. 6 rows of ``candidates`` (r = rank ≤ L).

    ``‖f_p − f_q‖ = ‖V_p − V_q‖`` for the raw normalised rows ``V`` of length 3N.
    """
    W = np.asarray(weights, dtype=np.float64)
    N = W.shape[0]
    R = gram_root(W - W.mean(0))
    blocks = []
    for c in range(3):
        D = rig.deltas[:, candidates, c].astype(np.float64)  # (L, n)
        G = R @ D
        norm = np.linalg.norm(G, axis=0)
        still = norm < STILL_STD * np.sqrt(N)
        scale = np.where(still, 0.0, np.sqrt(N) / np.where(still, 1.0, norm))
        blocks.append((G * scale).T)
    return np.hstack(blocks)


def gram_root(Wc: np.ndarray) -> np.ndarray:
    """An (r, L) matrix R with ``RᵀR = WcᵀWc`` (r = numerical rank), from the L × L Gram matrix.

    Cheaper than a QR of the (N, L) matrix and enough here: only the inner
    products ``dᵀ WcᵀWc e`` between delta columns matter.
    """
    G = Wc.T @ Wc
    lam, V = np.linalg.eigh(G)
    keep = lam > max(lam.max(initial=0.0), 0.0) * 1e-13
    return np.sqrt(lam[keep])[:, None] * V[:, keep].T


def marker_basis(rig, candidates: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Deltas at the candidates in mm, (n, 3, r): one 3 × r block per vertex.

    With ROM ``weights`` (N, L) the deltas are whitened by the weight
    covariance: block ``D_v Sᵀ`` with ``SᵀS = cov(W)``, so that
    ``Σ (D_v Sᵀ)ᵀ(D_v Sᵀ)`` is the information in the ROM's coordinates.
    """
    D = rig.deltas[:, candidates].astype(np.float64) * 1e3  # (L, n, 3)
    return np.ascontiguousarray(_whitened(D.transpose(1, 2, 0), weights))


def point_basis(rig, layout: Layout, weights: np.ndarray | None = None) -> np.ndarray:
    """:func:`marker_basis` of a layout's surface points (stabilisation markers...)."""
    _, D = layout.point_rig(rig)
    return _whitened((D * 1e3).transpose(1, 2, 0), weights)


def _whitened(A: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """``A`` (n, 3, L) in the ROM weights' coordinates (``A Sᵀ``, ``SᵀS = cov(W)``), or as it is without weights."""
    if weights is None:
        return A
    W = np.asarray(weights, dtype=np.float64)
    return A @ (gram_root(W - W.mean(0)) / np.sqrt(W.shape[0])).T


def trajectory_matrix(rigs: Any, roms: Any, candidates: np.ndarray) -> np.ndarray:
    """The paper's matrix V (eq. 6) for ``candidates``: rows of length 3·ΣN, float64.

    The plain route (positions of every frame, centred and scaled per
    coordinate); kept for checking :class:`KMeansLayout` and for the benchmark.
    Several rigs: each one's rows are normalised over its own ROM, then concatenated.
    """
    rigs = as_rig_list(rigs)
    parts = []
    for rig, W in zip(rigs, rom_weights(rigs, roms)):
        D = rig.deltas[:, candidates].astype(np.float64).reshape(rig.n_shapes, -1)
        X = (W @ D).reshape(W.shape[0], candidates.size, 3) + rig.neutral[candidates]
        X = X - X.mean(0)
        std = X.std(0)
        X = np.where(std < STILL_STD, 0.0, X / np.where(std < STILL_STD, 1.0, std))
        parts.append(X.transpose(1, 2, 0).reshape(candidates.size, -1))
    return np.hstack(parts)


def track_features(tracks: np.ndarray, *, rank: int | None = None) -> np.ndarray:
    """Features (n, ≤3r) of vertex tracks (N, n, 3) from any source, via each coordinate's SVD.

    Exact when ``rank`` is None (full rank); with ``rank`` the distances are
    those of the best rank-``rank`` approximation of each coordinate's rows.
    """
    T = np.asarray(tracks, dtype=np.float64)
    if T.ndim != 3 or T.shape[2] != 3:
        raise LayoutError(f"tracks must be (n_frames, n_vertices, 3), got {T.shape}")
    blocks = []
    for c in range(3):
        X = T[:, :, c] - T[:, :, c].mean(0)
        std = X.std(0)
        X = np.where(std < STILL_STD, 0.0, X / np.where(std < STILL_STD, 1.0, std))
        _, s, Vt = thin_svd(X)
        keep = s > s[0] * 1e-12 if s.size and s[0] > 0 else np.zeros(s.size, dtype=bool)
        if rank is not None:
            keep[rank:] = False
        blocks.append((s[keep, None] * Vt[keep]).T)
    return np.hstack(blocks)


class KMeansLayout(BaseEstimator):
    """K-means marker layout (Reverdy et al. 2015, §6.1).

    Parameters
    ----------
    n_markers : int, default=30
        Markers in the layout (stabilisation markers included).
    random_state : int, default=0
        Seeds the random choice of the initial centres (rows of the data).
    move_threshold_mm : float or None, default=1.0
        Only vertices some shape moves by more than this are observations.
    region : str or None, default="face"
        Rig region holding the candidate vertices (None: the whole mesh).
    min_spacing_mm : float or None, default=None
        Minimum marker distance; the paper has none. When the nearest vertex
        to a centroid is too close to a placed marker, the next nearest member
        of the cluster is taken.
    symmetric : bool, default=False
        Place mirror pairs: clusters are visited by size and each pick brings
        its mirror vertex, whose cluster then counts as served.
    exclude : sequence of str, default=()
        Exclusion zones (rig regions or landmark zones, see
        :func:`~mocaptools.layout.constraints.zone_vertices`).
    stabilisation : sequence of str, default=()
        Required head-stabilisation sites (e.g. ``("forehead", "temple_R",
        "temple_L")``); they count in ``n_markers``.
    n_init : int, default=1
        Random initialisations; the run with the lowest inertia wins.
    max_iter : int, default=300
    tol : float, default=1e-4
        scikit-learn's tolerance, relative to the variance of the raw eq. 6
        rows (rescaled internally so that the stopping rule is the same).
    init : {"random", "k-means++"}, default="random"
        Initial centres: random rows (the paper) or k-means++ seeding.
    n_threads : int or None, default=1
        BLAS/OpenMP threads used by ``fit`` (None: the library defaults). The
        reduced problem is small (about 9,000 × 159 on ICT): one thread ran
        the whole fit twice as fast as two on the project's shared 2-core
        machine, and leaves the other cores to parallel work.
    representative : {"observability", "centroid"}, default="observability"
        Which member of each cluster carries its marker. ``"centroid"`` is the
        paper's rule: the vertex nearest the centroid. ``"observability"``
        starts from it and swaps each cluster's vertex for another member of
        the same cluster while that lowers the A-optimal criterion of the
        rig's deltas at the markers (J, mm per unit weight): the expected
        squared error per mm² of isotropic marker noise of a least-squares
        fit, so that no shape is left unseen. Rig only (no take), constraints
        kept; without ``min_spacing_mm`` a swap keeps 10 mm from the others.
    observe : {"vertices", "weights"}, default="vertices"
        What the criterion's error is of: the mesh's vertices,
        ``trace(G (JᵀJ + αI)⁻¹)`` with ``G = Σ_v D_vᵀD_v / n_vertices`` over
        every vertex of the rig (the mean squared vertex error), or the
        weights, ``trace((JᵀJ + αI)⁻¹)`` (each shape counts the same).
    alpha : float, default=0.01
        The criterion's Tikhonov term, mm²: (0.1 mm noise)² over a unit weight
        variance, which caps a shape nothing sees at 1/α.
    swap_rounds : int, default=10
        Passes over the clusters at most (a pass without a swap ends it).

    Attributes
    ----------
    layout_ : Layout
    candidates_ : int array of shape (n_candidates,)
        Vertex ids of the observations.
    labels_ : int array of shape (n_candidates,)
        Cluster of each candidate vertex.
    cluster_centers_ : array of shape (n_clusters, n_features)
        Centroids in the exact reduced space (``n_features`` = 3 × rank of
        each centred ROM, summed over rigs).
    init_indices_ : int array of shape (n_clusters,)
        Rows of the candidates used as initial centres in the winning run
        (pass ``trajectory_matrix(...)[init_indices_]`` to a plain KMeans to
        check the result).
    marker_vertices_ : int array of shape (n_markers - n_stabilisation,)
    inertia_ : float
    n_iter_ : int
    a_optimality_ : float
        The criterion (``observe``) of the final markers (stabilisation
        markers included; summed over rigs), for either rule.
    a_optimality_centroid_ : float
        The same for the paper's centroid picks (before any swap).
    n_swaps_ : int
    """

    _parameter_constraints: dict = {
        **COMMON_CONSTRAINTS,
        "random_state": [RANDOM_STATE], "n_init": [COUNT], "max_iter": [COUNT], "tol": [NON_NEGATIVE],
        "init": [StrOptions({"random", "k-means++"})], "n_threads": [COUNT, None],
        "representative": [StrOptions(set(REPRESENTATIVES))], "alpha": [POSITIVE], "swap_rounds": [NON_NEGATIVE_INT],
        "observe": [StrOptions({"weights", "vertices"})],
    }

    def __init__(self, n_markers: int = 30, *, random_state: int = 0, move_threshold_mm: float | None = 1.0,
                 region: str | None = "face", min_spacing_mm: float | None = None, symmetric: bool = False,
                 exclude: Sequence[str] = (), stabilisation: Sequence[str] = (), n_init: int = 1,
                 max_iter: int = 300, tol: float = 1e-4, init: str = "random", n_threads: int | None = 1,
                 representative: str = "observability", alpha: float = 0.01, swap_rounds: int = 10,
                 observe: str = "vertices") -> None:
        self.n_markers = n_markers
        self.random_state = random_state
        self.move_threshold_mm = move_threshold_mm
        self.region = region
        self.min_spacing_mm = min_spacing_mm
        self.symmetric = symmetric
        self.exclude = exclude
        self.stabilisation = stabilisation
        self.n_init = n_init
        self.max_iter = max_iter
        self.tol = tol
        self.init = init
        self.n_threads = n_threads
        self.representative = representative
        self.alpha = alpha
        self.swap_rounds = swap_rounds
        self.observe = observe

    def _validate(self) -> None:
        validate(self)

    def fit(self, rigs: Any, roms: Any, *, progress: Progress | None = None) -> "KMeansLayout":
        """Cluster the ROM trajectories of one rig, or of several actors concatenated.

        Parameters
        ----------
        rigs : Rig or list of Rig
            Same topology for all.
        roms : Curves, (N, L) array, or a list of them (one per rig)
            ROM weight curves, conformed to each rig's shape names.
        progress : callable(stage, done, total), optional
        """
        self._validate()
        rigs = as_rig_list(rigs)
        weights = rom_weights(rigs, roms)
        with threadpool_limits(self.n_threads):
            self._start(rigs)
            feats = [rig_features(r, W, self.candidates_) for r, W in zip(rigs, weights)]
            raw_dim = 3 * sum(W.shape[0] for W in weights)
            self._cluster(np.hstack(feats), raw_dim, progress)
            sources = [_source(r) for r in (roms if isinstance(roms, (list, tuple)) else [roms])]
            self._place(rigs, provenance={"roms": sources})
        return self

    def fit_tracks(self, rig, tracks: np.ndarray, *, rank: int | None = None,
                   progress: Progress | None = None) -> "KMeansLayout":
        """Cluster vertex tracks (N, n_vertices, 3) that do not come from the rig's shapes.

        The rig gives the geometry (regions, spacing, mirror pairs); the
        motion-threshold filter uses its shapes. Distances come from each
        coordinate's SVD, exact unless ``rank`` truncates it.
        """
        self._validate()
        rigs = as_rig_list(rig)
        T = np.asarray(tracks, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (rigs[0].n_vertices, 3):
            raise LayoutError(f"tracks must be (n_frames, {rigs[0].n_vertices}, 3) for rig {rigs[0].name!r}, got {T.shape}")
        with threadpool_limits(self.n_threads):
            self._start(rigs)
            self._cluster(track_features(T[:, self.candidates_], rank=rank), 3 * T.shape[0], progress)
            self._place(rigs, provenance={"tracks": list(T.shape), "rank": rank})
        return self

    # -- steps ----------------------------------------------------------------
    def _start(self, rigs: list[Any]) -> None:
        self.n_clusters_ = start_candidates(self, rigs)

    def _cluster(self, F: np.ndarray, raw_dim: int, progress: Progress | None) -> None:
        rng = np.random.default_rng(self.random_state)
        k = self.n_clusters_
        tol = self.tol * F.shape[1] / max(raw_dim, 1)
        best = None
        for run in range(self.n_init):
            if progress:
                progress("kmeans", run, self.n_init)
            if self.init == "random":
                idx = rng.choice(F.shape[0], size=k, replace=False)
            else:
                _, idx = kmeans_plusplus(F, k, random_state=int(rng.integers(2**31 - 1)))
            km = KMeans(k, init=F[idx], n_init=1, algorithm="lloyd", max_iter=self.max_iter, tol=tol).fit(F)
            if best is None or km.inertia_ < best[0].inertia_:
                best = (km, np.asarray(idx, dtype=np.int64))
        if progress:
            progress("kmeans", self.n_init, self.n_init)
        km, idx = best
        self.features_ = F
        self.labels_ = km.labels_.astype(np.int64)
        self.cluster_centers_ = km.cluster_centers_
        self.inertia_ = float(km.inertia_)
        self.n_iter_ = int(km.n_iter_)
        self.init_indices_ = idx

    def _place(self, rigs: list[Any], provenance: dict[str, Any]) -> None:
        rig = rigs[0]
        F, labels, centres = self.features_, self.labels_, self.cluster_centers_
        fixed = Layout(self.stabilisation_markers_).positions(rig) if self.stabilisation_markers_ else None
        picker = Picker(rig, self.candidates_, self.min_spacing_mm, bool(self.symmetric), fixed, self._context)
        k = self.n_clusters_
        sizes = np.bincount(labels, minlength=k)
        order = np.lexsort((np.arange(k), -sizes))
        dist = {c: np.linalg.norm(F[labels == c] - centres[c], axis=1) for c in order}
        members = {c: np.flatnonzero(labels == c)[np.argsort(dist[c], kind="stable")] for c in order}
        served = np.zeros(k, dtype=bool)
        picks: list[list[int]] = []
        owners: list[int] = []
        base_ok = picker.feasible(2).copy()
        placed = 0
        for sweep in range(2):
            for c in order:
                if placed >= k:
                    break
                if served[c] and sweep == 0:
                    continue
                ok = picker.feasible(k - placed)
                in_cluster = members[c][ok[members[c]]]
                if in_cluster.size:
                    i = int(in_cluster[0])
                else:
                    pool = np.flatnonzero(ok)
                    if not pool.size:
                        raise picker.fail(k, placed)
                    i = int(pool[np.argmin(np.linalg.norm(F[pool] - centres[c], axis=1))])
                units = picker.take(i)
                served[labels[units]] = True
                picks.append(units)
                owners.append(int(c))
                placed += len(units)
            if placed >= k:
                break
        if placed < k:
            raise picker.fail(k, placed)
        spacing = picker.spacing if self.min_spacing_mm is not None else DEFAULT_SPACING_MM * 1e-3
        swaps = RepresentativeSwaps(rigs, self.candidates_, self.stabilisation_markers_, self.alpha, base_ok,
                                    picker.partner, picker.positions, spacing, vertices=self.observe == "vertices")
        self.a_optimality_centroid_ = swaps.criterion(picks)
        rounds = self.swap_rounds if self.representative == "observability" else 0
        picks, self.n_swaps_ = swaps.run(picks, [members[c] for c in owners], rounds)
        self.a_optimality_ = swaps.criterion(picks)
        self.marker_vertices_ = self.candidates_[np.concatenate(picks)]
        names = marker_names(picks, picker.positions, mirror_frame(rig) if self.symmetric else None,
                             prefix="K", symmetric=bool(self.symmetric))
        self.layout_ = _vertex_layout(rig, self.marker_vertices_, names, self.stabilisation_markers_,
                                      name=f"kmeans{self.n_markers}",
                                      provenance=_provenance(self, "kmeans", rigs) | provenance)


class RepresentativeSwaps:
    """Swaps of each cluster's marker vertex among the cluster's members that lower the A-optimal criterion.

    The criterion is ``Σ_rigs trace(G (M₀ + Σ_markers A_vᵀA_v)⁻¹)`` with
    ``A_v`` the 3 × L deltas (mm) at vertex ``v``, ``M₀ = αI`` plus the
    stabilisation markers' information, and ``G`` the identity (the summed
    variance of the weights a least-squares fit recovers, per mm² of
    isotropic marker noise) or, with ``vertices``, the rig's mean vertex
    Gram matrix (the mean squared vertex error). A swap
    replaces one pick (a vertex, or a mirror pair) by a member of the same
    cluster (with its partner) that keeps the spacing to every other marker;
    it is taken only when it lowers the criterion, so the criterion never
    rises. ``base_ok``: the candidates the constraints allow at all.
    """

    def __init__(self, rigs: list[Any], candidates: np.ndarray, stabilisation: list[Marker], alpha: float,
                 base_ok: np.ndarray, partner: np.ndarray, positions: np.ndarray, spacing: float, *,
                 vertices: bool = False) -> None:

        self.bases = [marker_basis(r, candidates) for r in rigs]
        L = self.bases[0].shape[-1]
        self.m0 = []
        for rig in rigs:
            M = alpha * np.eye(L)
            if stabilisation:
                U = point_basis(rig, Layout(stabilisation)).reshape(-1, L)
                M = M + U.T @ U
            self.m0.append(M)
        self.fixed = Layout(stabilisation).positions(rigs[0]) if stabilisation else np.zeros((0, 3))
        self.base_ok, self.partner, self.positions, self.spacing = base_ok, partner, positions, spacing
        self.gram = [_vertex_gram(r) if vertices else np.eye(L) for r in rigs]

    def information(self, units: list[int]) -> list[np.ndarray]:
        """``M₀ + Σ A_vᵀA_v`` over candidate indices ``units``, per rig."""
        out = []
        for A, M0 in zip(self.bases, self.m0):
            U = A[units].reshape(-1, A.shape[-1])
            out.append(M0 + U.T @ U)
        return out

    def criterion(self, picks: list[list[int]]) -> float:
        units = [u for p in picks for u in p]
        return float(sum(np.trace(G @ np.linalg.inv(M)) for G, M in zip(self.gram, self.information(units))))

    def run(self, picks: list[list[int]], pools: list[np.ndarray], rounds: int) -> tuple[list[list[int]], int]:
        """Up to ``rounds`` passes over the picks; each pick may move within its pool (its cluster's members)."""
        picks = [list(p) for p in picks]
        n_swaps = 0
        for _ in range(rounds):
            moved = False
            for j, pool in enumerate(pools):
                others = [u for i, p in enumerate(picks) if i != j for u in p]
                options = self._options(pool, others, len(picks[j]))
                if not options.size:
                    continue
                P = [np.linalg.inv(M) for M in self.information(others)]
                current = np.array([picks[j][0]])
                gain = sum(self._gain(A, Pi, G, options) for A, Pi, G in zip(self.bases, P, self.gram))
                here = sum(self._gain(A, Pi, G, current) for A, Pi, G in zip(self.bases, P, self.gram))[0]
                best = int(np.argmax(gain))
                if int(options[best]) != picks[j][0] and gain[best] > here + 1e-12 * max(abs(here), 1.0):
                    picks[j] = self._unit(int(options[best]))
                    n_swaps += 1
                    moved = True
            if not moved:
                break
        return picks, n_swaps

    def _unit(self, i: int) -> list[int]:
        return [i] if self.partner[i] == i else [i, int(self.partner[i])]

    def _options(self, pool: np.ndarray, others: list[int], size: int) -> np.ndarray:
        """Members of ``pool`` that (with their partner) make a pick of ``size`` markers clear of ``others``."""
        pool = pool[self.base_ok[pool]]
        pool = pool[(self.partner[pool] != pool) == (size == 2)]
        taken = np.vstack([self.positions[others], self.fixed]) if others or len(self.fixed) else np.zeros((0, 3))
        if size == 2 and self.spacing > 0:  # a mirror pair's own two markers keep the spacing too
            pair_gap = np.linalg.norm(self.positions[pool] - self.positions[self.partner[pool]], axis=1)
            pool = pool[pair_gap >= self.spacing * (1 - 1e-9)]
        if self.spacing > 0 and len(taken):
            limit = self.spacing * (1 - 1e-9)
            clear = np.ones(pool.size, dtype=bool)
            for ids in (pool, self.partner[pool]):
                clear &= np.linalg.norm(self.positions[ids][:, None] - taken[None], axis=2).min(1) >= limit
            pool = pool[clear]
        elif others:
            pool = pool[~(np.isin(pool, others) | np.isin(self.partner[pool], others))]
        return pool

    def _gain(self, A: np.ndarray, P: np.ndarray, G: np.ndarray, options: np.ndarray) -> np.ndarray:
        """``trace(GP) − trace(G(P⁻¹ + UᵀU)⁻¹)`` for each option's block U (its 3 rows, plus its partner's)."""
        U = A[options]
        pair = self.partner[options] != options
        if pair.any():
            U = np.concatenate([U, A[self.partner[options]]], axis=1)
        UP = U @ P
        S = UP @ U.transpose(0, 2, 1)
        T = UP @ G @ UP.transpose(0, 2, 1)
        eye = np.eye(S.shape[1])
        return np.trace(np.linalg.solve(eye + S, T), axis1=1, axis2=2)


def _vertex_gram(rig) -> np.ndarray:
    """``Σ_v D_vᵀD_v / n_vertices`` (mm²): with it the criterion is the mean squared vertex error, not the weights'."""
    D = rig.deltas.reshape(rig.n_shapes, -1).astype(np.float64) * 1e3
    return D @ D.T / rig.n_vertices


def start_candidates(est: BaseEstimator, rigs: list[Any]) -> int:
    """Set ``stabilisation_markers_`` and ``candidates_`` of a vertex-picking layout; return the free marker count.

    Shared by every estimator with ``n_markers``, ``stabilisation``, ``region``,
    ``exclude`` and ``move_threshold_mm``: one place for the checks and their wording.
    """
    est.stabilisation_markers_ = stabilisation_markers(rigs[0], list(est.stabilisation))
    n_free = est.n_markers - len(est.stabilisation_markers_)
    if n_free < 1:
        raise LayoutError(
            f"{est.n_markers} markers cannot hold {len(est.stabilisation_markers_)} stabilisation markers "
            "and at least one expression marker"
        )
    est._context = describe_candidates(est.region, est.exclude, est.move_threshold_mm)
    est.candidates_ = candidate_vertices(rigs, region=est.region, exclude=list(est.exclude),
                                         move_threshold_mm=est.move_threshold_mm)
    if est.candidates_.size < n_free:
        raise LayoutError(_too_many(est.n_markers, len(est.stabilisation_markers_), rigs[0],
                                    est.candidates_.size, est._context))
    return n_free


def _too_many(k: int, n_stab: int, rig, n_candidates: int, context: str) -> str:
    stab = f" ({n_stab} of them stabilisation)" if n_stab else ""
    return (f"{k} markers requested{stab} but rig {rig.name!r} has only {n_candidates} "
            f"candidate vertices{context}")


def _vertex_layout(rig, vertices: np.ndarray, names: list[tuple[str, str | None]], extra: list[Marker], *,
                   name: str, provenance: dict[str, Any]) -> Layout:
    tri_of, corner_of = vertex_triangles(rig)
    markers = []
    for v, (label, mirror) in zip(vertices, names):
        bary = [0.0, 0.0, 0.0]
        bary[corner_of[v]] = 1.0
        markers.append(Marker(label, int(tri_of[v]), tuple(bary), int(v), mirror))
    return Layout(markers + list(extra), name, provenance)


def _source(obj: Any) -> str:
    meta = getattr(obj, "meta", None) or {}
    return str(meta.get("source", meta.get("generator", type(obj).__name__)))


def _provenance(est: BaseEstimator, method: str, rigs: list[Any]) -> dict[str, Any]:
    params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in est.get_params().items()}
    return {
        "method": method,
        "n_markers": est.n_markers,
        "seed": params.get("random_state"),  # the file format's name for it
        "params": params,
        "rigs": [r.name for r in rigs],
        "rig_files": [str(r.meta.get("source", "")) for r in rigs],
    }
