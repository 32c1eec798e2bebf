"""Error-driven layouts: greedy D-optimal choice and block-pivoted QR over vertices.

The paper's K-means groups vertices that move alike; it never asks how well
the weights can be recovered from the chosen markers. For a linear rig the
markers see ``x = x0 + D w`` (D: the deltas at the markers), so a solver's
error is governed by the normal matrix ``Σ_markers D_vᵀ D_v``. Two classic
sensor-placement rules act on it, choosing the x, y and z of a vertex
together:

* :class:`GreedyLayout` — greedy D-optimal design (Le et al. 2013 use a
  related error-driven choice): add the vertex that most increases
  ``log det(Σ D_vᵀ D_v + αI)``, the log-volume of the information about the
  weights (``α`` a small Tikhonov term, noise variance over prior variance).
* :class:`QRLayout` — block-pivoted QR in the spirit of PySensors' QR
  pivoting: take the vertex whose 3 columns keep the largest norm after
  projecting out those already taken. Once the L-dimensional weight space is
  spanned (≈ L/3 markers) the residuals vanish and a new pass starts from the
  full columns.

Both run on the blendshape deltas, optionally whitened by the ROM's weight
covariance (``prior="rom"``: the deltas as the ROM moves them, i.e. a Bayesian
D-optimal design with the ROM as prior), and obey the constraints of
:mod:`~mocaptools.layout.constraints` (minimum spacing, default 10 mm;
exclusion zones; symmetry; stabilisation markers).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from ..sklearn_api import BaseEstimator

from ..errors import LayoutError
from ..linalg import thin_svd
from ..params import POSITIVE, StrOptions
from .constraints import (
    DEFAULT_EXCLUDE,
    DEFAULT_SPACING_MM,
    Picker,
    COMMON_CONSTRAINTS,
    validate,
    marker_names,
)
from .base import Progress, per_marker, select
from .core import Layout
from .geometry import mirror_frame
from .kmeans import (_provenance, _source, _vertex_layout, as_rig_list, marker_basis, point_basis, rom_weights,
                     start_candidates)



def log_det_information(blocks: np.ndarray, alpha: float) -> float:
    """``log det(Σ_v A_vᵀ A_v + αI)`` of marker blocks (m, 3, r): the D-optimal criterion."""
    r = blocks.shape[-1]
    U = blocks.reshape(-1, r)
    return float(np.linalg.slogdet(U.T @ U + alpha * np.eye(r))[1])


class _Base(BaseEstimator):
    """Shared validation, setup and output of the error-driven methods."""

    _method = ""
    _prefix = "G"

    _parameter_constraints: dict = {**COMMON_CONSTRAINTS, "prior": [StrOptions({"identity", "rom"})]}

    def _validate(self) -> None:
        validate(self)

    def _setup(self, rigs: Any, roms: Any) -> tuple[list[Any], list[np.ndarray | None]]:
        self._validate()
        rigs = as_rig_list(rigs)
        if self.prior == "rom" and roms is None:
            raise LayoutError(f"{type(self).__name__}(prior='rom') needs ROM curves")
        weights: list[np.ndarray | None] = rom_weights(rigs, roms) if roms is not None else [None] * len(rigs)
        if self.prior == "identity":
            weights = [None] * len(rigs)
        self._n_free = start_candidates(self, rigs)
        return rigs, weights

    def _picker(self, rig) -> Picker:
        fixed = Layout(self.stabilisation_markers_).positions(rig) if self.stabilisation_markers_ else None
        return Picker(rig, self.candidates_, self.min_spacing_mm, bool(self.symmetric), fixed, self._context)

    def _finish(self, rigs: list[Any], picker: Picker, picks: list[list[int]], roms: Any, extra: dict[str, Any]) -> None:
        rig = rigs[0]
        self.marker_vertices_ = self.candidates_[np.concatenate(picks)] if picks else np.zeros(0, dtype=np.int64)
        names = marker_names(picks, picker.positions, mirror_frame(rig) if self.symmetric else None,
                             prefix=self._prefix, symmetric=bool(self.symmetric))
        rom_list = [] if roms is None else (roms if isinstance(roms, (list, tuple)) else [roms])
        prov = _provenance(self, self._method, rigs) | {"roms": [_source(r) for r in rom_list]} | extra
        self.layout_ = _vertex_layout(rig, self.marker_vertices_, names, self.stabilisation_markers_,
                                      name=f"{self._method}{self.n_markers}", provenance=prov)


class GreedyLayout(_Base):
    """Greedy D-optimal marker layout.

    Parameters
    ----------
    n_markers : int, default=30
        Markers in the layout (stabilisation markers included).
    alpha : float, default=0.1
        Tikhonov term of the normal matrix, mm² (marker noise variance over
        the prior variance of a weight; 0.1 ≈ 0.3 mm noise on unit weights).
    prior : {"identity", "rom"}, default="identity"
        Weight prior: unit variance per shape, or the ROM's covariance.
    min_spacing_mm : float or None, default=10.0
    symmetric : bool, default=False
        Choose mirror pairs (scored per marker) and midline vertices.
    exclude : sequence of str, default=DEFAULT_EXCLUDE
        Eyelid margins, inner lips, nostrils and hairline.
    stabilisation : sequence of str, default=()
        Required head-stabilisation sites, counted in ``n_markers``; their
        information is included before the first choice.
    region : str or None, default="face"
    move_threshold_mm : float or None, default=1.0

    Attributes
    ----------
    layout_ : Layout
    candidates_ : int array of shape (n_candidates,)
    marker_vertices_ : int array
        Chosen vertices, in order of choice.
    gains_ : float array
        Increase of the criterion at each pick, per marker.
    log_det_ : float
        Final ``log det`` (summed over rigs).
    """

    _method = "greedy"
    _prefix = "G"
    _parameter_constraints: dict = {**_Base._parameter_constraints, "alpha": [POSITIVE]}

    def __init__(self, n_markers: int = 30, *, alpha: float = 0.1, prior: str = "identity",
                 min_spacing_mm: float | None = DEFAULT_SPACING_MM, symmetric: bool = False,
                 exclude: Sequence[str] = DEFAULT_EXCLUDE, stabilisation: Sequence[str] = (),
                 region: str | None = "face", move_threshold_mm: float | None = 1.0) -> None:
        self.n_markers = n_markers
        self.alpha = alpha
        self.prior = prior
        self.min_spacing_mm = min_spacing_mm
        self.symmetric = symmetric
        self.exclude = exclude
        self.stabilisation = stabilisation
        self.region = region
        self.move_threshold_mm = move_threshold_mm


    def fit(self, rigs: Any, roms: Any = None, *, progress: Progress | None = None) -> "GreedyLayout":
        """Choose the markers on one rig (or several actors: the sum of their log dets).

        ``roms`` (Curves or (N, L) weights, one per rig) are needed for
        ``prior="rom"`` and otherwise only recorded.
        """
        rigs, weights = self._setup(rigs, roms)
        picker = self._picker(rigs[0])
        bases = [marker_basis(r, self.candidates_, w) for r, w in zip(rigs, weights)]
        minv = []
        for rig, w, A in zip(rigs, weights, bases):
            r = A.shape[-1]
            M = self.alpha * np.eye(r)
            if self.stabilisation_markers_:
                U = point_basis(rig, Layout(self.stabilisation_markers_), w).reshape(-1, r)
                M = M + U.T @ U
            minv.append(np.linalg.inv(M))
        crit = _LogDet(bases, minv)
        picks, gains = select(picker, self._n_free, crit, method=self._method, progress=progress)
        self.gains_ = np.array(gains)
        self.log_det_ = float(sum(-np.linalg.slogdet(Mi)[1] for Mi in crit.minv))
        self._finish(rigs, picker, picks, roms, {"alpha": self.alpha, "log_det": self.log_det_})
        return self


class _LogDet:
    """Greedy D-optimal criterion: gain in log det of the information, summed over rigs (``minv``: their inverses)."""

    def __init__(self, bases: list[np.ndarray], minv: list[np.ndarray]) -> None:
        self.bases, self.minv = bases, minv

    def score(self, idx: np.ndarray, partner: np.ndarray) -> np.ndarray:
        return per_marker(sum(_gain(A, Mi, idx, partner) for A, Mi in zip(self.bases, self.minv)), idx, partner)

    def update(self, units: list[int]) -> None:
        for a, (A, Mi) in enumerate(zip(self.bases, self.minv)):
            U = A[units].reshape(-1, A.shape[-1])
            MU = Mi @ U.T
            self.minv[a] = Mi - MU @ np.linalg.solve(np.eye(U.shape[0]) + U @ MU, MU.T)


def _gain(A: np.ndarray, Minv: np.ndarray, idx: np.ndarray, partner: np.ndarray) -> np.ndarray:
    """``log det(I + U M⁻¹ Uᵀ)`` for each candidate's block U (its 3 rows, plus its partner's)."""
    T = A[idx] @ Minv  # (m, 3, r)
    S = T @ A[idx].transpose(0, 2, 1)
    out = np.linalg.slogdet(np.eye(3) + S)[1]
    pair = partner != idx
    if pair.any():
        j = partner[pair]
        Tj = A[j] @ Minv
        Sij = T[pair] @ A[j].transpose(0, 2, 1)
        Sjj = Tj @ A[j].transpose(0, 2, 1)
        top = np.concatenate([S[pair], Sij], axis=2)
        bottom = np.concatenate([Sij.transpose(0, 2, 1), Sjj], axis=2)
        out[pair] = np.linalg.slogdet(np.eye(6) + np.concatenate([top, bottom], axis=1))[1]
    return out


class QRLayout(_Base):
    """Block-pivoted QR marker layout (PySensors-style QR pivoting over vertices).

    Parameters
    ----------
    n_markers : int, default=30
    prior : {"identity", "rom"}, default="identity"
        Columns are the deltas, or the deltas as the ROM moves them.
    min_spacing_mm : float or None, default=10.0
        Without spacing (None) the pivots crowd where the deltas are largest.
    symmetric, exclude, stabilisation, region, move_threshold_mm
        As :class:`GreedyLayout`.

    Attributes
    ----------
    layout_ : Layout
    candidates_ : int array
    marker_vertices_ : int array
        Pivots, in order.
    residuals_ : float array
        Squared residual norm of each pivot block when taken (per marker).
    n_passes_ : int
        QR passes (a new one starts when the weight space is spanned).
    """

    _method = "qr"
    _prefix = "Q"

    def __init__(self, n_markers: int = 30, *, prior: str = "identity",
                 min_spacing_mm: float | None = DEFAULT_SPACING_MM, symmetric: bool = False,
                 exclude: Sequence[str] = DEFAULT_EXCLUDE, stabilisation: Sequence[str] = (),
                 region: str | None = "face", move_threshold_mm: float | None = 1.0) -> None:
        self.n_markers = n_markers
        self.prior = prior
        self.min_spacing_mm = min_spacing_mm
        self.symmetric = symmetric
        self.exclude = exclude
        self.stabilisation = stabilisation
        self.region = region
        self.move_threshold_mm = move_threshold_mm

    def fit(self, rigs: Any, roms: Any = None, *, progress: Progress | None = None) -> "QRLayout":
        """Pivot over the candidate vertices of one rig (several rigs: their columns stacked)."""
        rigs, weights = self._setup(rigs, roms)
        picker = self._picker(rigs[0])
        B = np.concatenate([marker_basis(r, self.candidates_, w) for r, w in zip(rigs, weights)], axis=2)
        full = B.transpose(0, 2, 1).copy()  # (n, r, 3): each vertex's 3 columns
        r = full.shape[1]
        res = full.copy()
        basis = np.zeros((r, 0))
        if self.stabilisation_markers_:
            S = np.concatenate([point_basis(g, Layout(self.stabilisation_markers_), w)
                                for g, w in zip(rigs, weights)], axis=2)
            basis = _extend(basis, S.transpose(0, 2, 1).transpose(1, 0, 2).reshape(r, -1))
            res = _project_out(full, basis)
        crit = _Pivots(full, res, basis)
        picks, residuals = select(picker, self._n_free, crit, method=self._method, progress=progress)
        self.residuals_ = np.array(residuals)
        self.n_passes_ = crit.passes
        self._finish(rigs, picker, picks, roms, {"passes": crit.passes})
        return self


class _Pivots:
    """QR criterion: squared residual norm of each candidate's 3 columns (per marker for a pair).

    When the weight space is spanned (every residual ~0) a new pass starts
    from the full columns: no pick that round.
    """

    def __init__(self, full: np.ndarray, res: np.ndarray, basis: np.ndarray) -> None:
        self.full, self.res, self.basis = full, res, basis
        self.scale = float((full**2).sum((1, 2)).max()) or 1.0
        self.passes = 1

    def score(self, idx: np.ndarray, partner: np.ndarray) -> np.ndarray | None:
        norm = (self.res[idx] ** 2).sum((1, 2))
        pair = partner != idx
        norm[pair] = 0.5 * (norm[pair] + (self.res[partner[pair]] ** 2).sum((1, 2)))
        if norm.max() <= 1e-10 * self.scale:
            self.basis = np.zeros((self.full.shape[1], 0))
            self.res = self.full.copy()
            self.passes += 1
            return None
        return norm

    def update(self, units: list[int]) -> None:
        r, k = self.full.shape[1], self.basis.shape[1]
        self.basis = _extend(self.basis, self.res[units].transpose(1, 0, 2).reshape(r, -1))
        self.res = _project_out(self.res, self.basis[:, k:])


def _extend(basis: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """Orthonormal basis (r, k) extended by the new directions of ``columns`` (r, m)."""
    if basis.shape[1]:
        columns = columns - basis @ (basis.T @ columns)
    if not columns.size:
        return basis
    q, s, _ = thin_svd(columns)
    ref = max(s[0] if s.size else 0.0, 1e-300)
    keep = s > 1e-9 * ref
    out = np.hstack([basis, q[:, keep]])
    out = out[:, : basis.shape[0]]
    return out


def _project_out(columns: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Columns (n, r, 3) minus their projection on orthonormal directions ``basis`` (r, k)."""
    if not basis.shape[1]:
        return columns.copy()
    return columns - basis @ (basis.T @ columns)


__all__ = ["GreedyLayout", "QRLayout", "log_det_information", "marker_basis", "point_basis"]
