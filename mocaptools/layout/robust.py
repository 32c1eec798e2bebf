"""A layout optimised for robustness: least expected vertex error under a capture-noise model.

The error-driven layouts of :mod:`~mocaptools.layout.greedy` maximise the
information about the weights and assume perfect markers. Real markers
jitter, drift and are glued a few millimetres off their place. Here the
markers are chosen to minimise the *expected vertex error* of a linear
MAP estimate of the weights under that noise.

The model (all lengths in mm). A marker at skin point ``p`` reads
``x = x0(p) + D(p) w + n``. Its noise ``n`` has covariance

``N_p = (σ_jitter² + σ_drift²) I + (s_p σ_mis)² E_w[(T_p + J_p(w)) (T_p + J_p(w))ᵀ]``

where the second term is misplacement: the marker sits at ``p + T_p δ``
(δ ~ N(0, I₂) along the skin, ``T_p`` the 3 × 2 tangent frame, ``s_p`` the
region scale of :data:`~mocaptools.layout.geometry.DEFAULT_REGION_SCALE`,
shared with :class:`~mocaptools.simulate.noise.Misplacement`), so its
neutral moves by ``T_p δ`` and its motion by ``J_p(w) δ = Σ_l w_l ∂D_l/∂t δ``
— a Jacobian-weighted term that is large where the deltas change quickly
along the skin (lip and eyelid edges) and small on smooth regions. The
expectation over w uses the ROM's first and second moments. With the prior
``w ~ N(μ, Σ_w)`` (ROM covariance) and the markers ``S``:

- ``estimator="isotropic"`` (default): the estimate assumes one noise
  variance ``s²`` on every coordinate, as the rig-aware solvers (``lsq``,
  ``prior``) do. With ``P = (Σ_w⁻¹ + Σ D_pᵀD_p / s²)⁻¹`` its error
  covariance is ``P Q P``, ``Q = Σ_w⁻¹ + Σ D_pᵀ N_p D_p / s⁴``;
- ``estimator="bayes"``: the estimate knows every ``N_p`` (the best linear
  estimator); its error covariance is ``(Σ_w⁻¹ + Σ D_pᵀ N_p⁻¹ D_p)⁻¹``.

The expected mean squared vertex error over the evaluation region is the
trace of ``G`` times that covariance, ``G = mean_v D_vᵀ D_v`` over its vertices.

:class:`RobustLayout` adds markers greedily, each time the candidate (or
mirror pair) whose rank-3 (rank-6) update lowers the error most per marker,
under the constraints of the other methods (spacing, exclusion zones,
symmetry, stabilisation markers). :func:`expected_error` evaluates the same
criterion for any layout, so layouts from other methods can be compared on
it before any simulation. :func:`~mocaptools.simulate.noise.Misplacement` and
this model agree within a few per cent on the noise of a marker set
(``tests/test_layout_robust.py``); how much the criterion's ranking of
layouts carries over to a full capture simulation is what a study measures.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import LayoutError
from ..params import NON_NEGATIVE, POSITIVE, StrOptions
from .constraints import DEFAULT_EXCLUDE, DEFAULT_SPACING_MM, LayoutParameterError, validate
from .base import Progress, per_marker, select
from .core import Layout
from .geometry import DEFAULT_REGION_SCALE, region_scales
from .greedy import _Base
from .kmeans import as_rig_list, gram_root, rom_weights



def _default_scales() -> dict[str, float]:
    return dict(DEFAULT_REGION_SCALE)


def _tangent_frames(normals: np.ndarray) -> np.ndarray:
    """Orthonormal tangent frames (n, 3, 2) perpendicular to unit ``normals`` (n, 3)."""
    ref = np.where(np.abs(normals[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(normals, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normals, e1)
    return np.stack([e1, e2], axis=2)


def skin_gradients(rig, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent frames (n, 3, 2) and tangent derivatives of the deltas (n, L, 3, 2) at ``vertices``.

    ``G[i, l, :, a]`` is how the delta of shape ``l`` (mm per unit weight)
    changes per mm along tangent ``a`` at vertex ``vertices[i]``: a least
    squares fit over the vertex's one-ring neighbours in its tangent plane.
    """
    from .geometry import vertex_normals

    vertices = np.asarray(vertices, dtype=np.int64)
    n = vertices.size
    L = rig.n_shapes
    index = -np.ones(rig.n_vertices, dtype=np.int64)
    index[vertices] = np.arange(n)
    T = rig.triangles
    edges = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    edges = np.unique(np.concatenate([edges, edges[:, ::-1]]), axis=0)
    edges = edges[index[edges[:, 0]] >= 0]
    frames = _tangent_frames(vertex_normals(rig)[vertices])
    a, b = edges[:, 0], edges[:, 1]
    row = index[a]
    d = (rig.neutral[b] - rig.neutral[a]) * 1e3  # mm
    t = np.einsum("ec,eca->ea", d, frames[row])  # (E, 2) tangent coordinates
    dD = (rig.deltas[:, b].astype(np.float64) - rig.deltas[:, a].astype(np.float64)) * 1e3  # (L, E, 3)
    A = np.zeros((n, 2, 2))
    np.add.at(A, row, t[:, :, None] * t[:, None, :])
    B = np.zeros((n, L * 3, 2))
    np.add.at(B, row, dD.transpose(1, 0, 2).reshape(-1, L * 3)[:, :, None] * t[:, None, :])
    scale = np.trace(A, axis1=1, axis2=2)[:, None, None]
    A = A + 1e-9 * np.where(scale > 0, scale, 1.0) * np.eye(2)
    G = B @ np.linalg.inv(A)  # (n, 3L, 2)
    return frames, G.reshape(n, L, 3, 2)


def point_gradients(rig, triangles: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`skin_gradients` at surface points: corner gradients and normals interpolated (exact at a vertex)."""
    triangles = np.asarray(triangles, dtype=np.int64)
    corners = rig.triangles[triangles]  # (m, 3)
    uniq, inv = np.unique(corners, return_inverse=True)
    frames_v, G_v = skin_gradients(rig, uniq)
    ambient = np.einsum("nlcb,nab->nlca", G_v, frames_v)  # (u, L, 3, 3): 3-D offset → delta change
    full = np.einsum("mk,mklca->mlca", np.asarray(bary, dtype=np.float64), ambient[inv.reshape(corners.shape)])
    from .geometry import vertex_normals

    nrm = np.einsum("mk,mkc->mc", np.asarray(bary, dtype=np.float64), vertex_normals(rig)[corners])
    frames = _tangent_frames(nrm / np.linalg.norm(nrm, axis=1, keepdims=True))
    return frames, np.einsum("mlca,mab->mlcb", full, frames)


ESTIMATORS = ("isotropic", "bayes")


def _block_noise(N: np.ndarray, parts: list[np.ndarray]) -> np.ndarray:
    """Block-diagonal noise (q, 3m, 3m) of m markers per row from their (q, 3, 3) covariances."""
    m = len(parts)
    out = np.zeros((parts[0].shape[0], 3 * m, 3 * m))
    for i, idx in enumerate(parts):
        out[:, 3 * i:3 * i + 3, 3 * i:3 * i + 3] = N[idx]
    return out


class _ErrorModel:
    """Expected vertex error of a linear MAP estimate of the weights on one rig, updated marker by marker.

    ``estimator="bayes"``: the estimate knows each marker's noise covariance
    (the best linear estimator); the error covariance is the posterior ``Σ``.
    ``estimator="isotropic"``: the estimate assumes the same noise ``s²`` on
    every coordinate, as the rig-aware solvers do; with ``P`` its posterior
    under that assumption and ``Q = Σ_w⁻¹ + Σ Uᵀ N U / s⁴`` the error
    covariance is ``P Q P``. The mean squared vertex error is ``tr(G · cov)``.
    """

    def __init__(self, rig, weights: np.ndarray | None, *, evaluate_region: str | None, prior_floor: float,
                 estimator: str = "bayes") -> None:
        L = rig.n_shapes
        if evaluate_region is not None and evaluate_region not in rig.regions:
            raise LayoutError(f"rig {rig.name!r} has no region {evaluate_region!r} to measure the vertex error on")
        ids = rig.regions[evaluate_region] if evaluate_region is not None else np.arange(rig.n_vertices)
        D = rig.deltas[:, ids].astype(np.float64).reshape(L, -1) * 1e3
        self.G = D @ D.T / len(ids)
        if weights is None:
            prior = np.eye(L)
            self.moments = np.eye(L + 1)
        else:
            W = np.asarray(weights, dtype=np.float64)
            prior = np.cov(W, rowvar=False).reshape(L, L)
            Z = np.hstack([np.ones((W.shape[0], 1)), W])
            self.moments = gram_root(Z) / np.sqrt(W.shape[0])
        floor = prior_floor * max(float(np.trace(prior)) / L, 1e-12)
        self.Sigma = prior + floor * np.eye(L)
        self.estimator = estimator
        self.Q = np.linalg.inv(self.Sigma)
        self.s2 = 1.0

    def noise(self, frames: np.ndarray, grads: np.ndarray, white_var: float, mis_var: np.ndarray) -> np.ndarray:
        """Noise covariance (m, 3, 3) mm² of markers with tangent frames and delta gradients."""
        stack = np.concatenate([frames[:, None], grads], axis=1)  # (m, L+1, 3, 2)
        H = np.einsum("rj,mjab->mrab", self.moments, stack)
        C = np.einsum("mrab,mrcb->mac", H, H)
        return white_var * np.eye(3) + mis_var[:, None, None] * C

    @property
    def covariance(self) -> np.ndarray:
        """Error covariance of the weights (L, L)."""
        if self.estimator == "bayes":
            return self.Sigma
        return self.Sigma @ self.Q @ self.Sigma

    @property
    def mse(self) -> float:
        return float(np.trace(self.G @ self.covariance))

    def _block_gains(self, U: np.ndarray, N: np.ndarray) -> np.ndarray:
        """Decrease of the mean squared vertex error for blocks U (q, b, L) with noise N (q, b, b)."""
        P, G = self.Sigma, self.G
        A = U @ P  # (q, b, L)
        if self.estimator == "bayes":
            S = A @ U.transpose(0, 2, 1) + N
            B = A @ G @ A.transpose(0, 2, 1)
            return np.trace(np.linalg.solve(S, B), axis1=1, axis2=2)
        At = A.transpose(0, 2, 1)
        S = self.s2 * np.eye(U.shape[1]) + A @ U.transpose(0, 2, 1)
        X1 = A @ (self.Q @ P @ G) @ At
        Y = A @ self.Q @ At
        Z = A @ G @ At
        SiZ = np.linalg.solve(S, Z)
        SiYN = np.linalg.solve(S, Y + N)
        delta = -2.0 * np.trace(np.linalg.solve(S, X1), axis1=1, axis2=2) + np.einsum("qij,qji->q", SiYN, SiZ)
        return -delta

    def gains(self, U: np.ndarray, N: np.ndarray, idx: np.ndarray, partner: np.ndarray) -> np.ndarray:
        """Decrease of the error for each candidate (with its partner's block for mirror pairs)."""
        out = self._block_gains(U[idx], N[idx])
        pair = partner != idx
        if pair.any():
            Up = np.concatenate([U[idx[pair]], U[partner[pair]]], axis=1)
            out[pair] = self._block_gains(Up, _block_noise(N, [idx[pair], partner[pair]]))
        return out

    def observe(self, U: np.ndarray, N: np.ndarray) -> None:
        """Condition on markers with blocks U (m, 3, L) and noise N (m, 3, 3)."""
        m = U.shape[0]
        Uf = U.reshape(3 * m, -1)
        Nf = _block_noise(N, [np.array([i]) for i in range(m)])[0]
        SU = self.Sigma @ Uf.T
        if self.estimator == "bayes":
            self.Sigma = self.Sigma - SU @ np.linalg.solve(Uf @ SU + Nf, SU.T)
        else:
            self.Sigma = self.Sigma - SU @ np.linalg.solve(Uf @ SU + self.s2 * np.eye(3 * m), SU.T)
            self.Q = self.Q + Uf.T @ Nf @ Uf / self.s2**2
        self.Sigma = 0.5 * (self.Sigma + self.Sigma.T)


class RobustLayout(_Base):
    """Markers that minimise the expected vertex error under jitter, drift and misplacement.

    Parameters
    ----------
    n_markers : int, default=30
        Markers in the layout (stabilisation markers included).
    jitter_mm : float, default=0.5
        Sensor noise σ per axis.
    misplacement_mm : float, default=2.0
        Gluing error σ per tangent axis along the skin (times the region scale).
    drift_mm : float, default=0.0
        Low-frequency sensor drift σ per axis (counted as extra white noise).
    region_scale : dict or None, default=None
        Misplacement scale per rig region; None: the
        :data:`~mocaptools.layout.geometry.DEFAULT_REGION_SCALE` (eyes 0.5 ... jaw 1.5).
    prior : {"rom", "identity"}, default="rom"
        Weight prior and moments: the ROM's, or unit variance per shape around 0.
    estimator : {"isotropic", "bayes"}, default="isotropic"
        Whose error is minimised: a MAP estimate assuming one noise level on
        every coordinate (what the rig-aware solvers do), or the best linear
        estimator that knows each marker's noise covariance.
    assumed_noise_mm : float or None, default=None
        The isotropic estimate's noise σ per axis; None: the noise model's
        white part plus a tangent offset of ``misplacement_mm`` (2/3 of its
        variance per axis).
    evaluate_region : str or None, default="face"
        Vertices whose error is minimised (None: all).
    prior_floor : float, default=1e-3
        Added to the prior variance of every shape, relative to the mean
        variance (shapes the ROM never moves still count a little).
    min_spacing_mm, symmetric, exclude, stabilisation, region, move_threshold_mm
        As :class:`~mocaptools.layout.greedy.GreedyLayout`.

    Attributes
    ----------
    layout_ : Layout
    candidates_ : int array of shape (n_candidates,)
    marker_vertices_ : int array
        Chosen vertices, in order of choice.
    gains_ : float array
        Decrease of the expected mean squared vertex error (mm², averaged
        over rigs) per marker at each pick.
    prior_rms_mm_ : float
        Expected vertex RMS with no marker (the prior alone).
    expected_rms_mm_ : float
        Expected vertex RMS (mm) of the estimate with the chosen markers
        under the noise model (root of the mean over rigs).
    expected_rms_path_ : float array
        The same after each pick.
    """

    _method = "robust"
    _prefix = "R"
    _parameter_constraints: dict = {
        **_Base._parameter_constraints,
        "jitter_mm": [NON_NEGATIVE], "misplacement_mm": [NON_NEGATIVE], "drift_mm": [NON_NEGATIVE],
        "region_scale": [Mapping, None], "estimator": [StrOptions(set(ESTIMATORS))],
        "assumed_noise_mm": [POSITIVE, None], "evaluate_region": [str, None], "prior_floor": [POSITIVE],
    }

    def __init__(self, n_markers: int = 30, *, jitter_mm: float = 0.5, misplacement_mm: float = 2.0,
                 drift_mm: float = 0.0, region_scale: Mapping[str, float] | None = None, prior: str = "rom",
                 estimator: str = "isotropic", assumed_noise_mm: float | None = None,
                 evaluate_region: str | None = "face", prior_floor: float = 1e-3,
                 min_spacing_mm: float | None = DEFAULT_SPACING_MM, symmetric: bool = False,
                 exclude: Sequence[str] = DEFAULT_EXCLUDE, stabilisation: Sequence[str] = (),
                 region: str | None = "face", move_threshold_mm: float | None = 1.0) -> None:
        self.n_markers = n_markers
        self.jitter_mm = jitter_mm
        self.misplacement_mm = misplacement_mm
        self.drift_mm = drift_mm
        self.region_scale = region_scale
        self.prior = prior
        self.estimator = estimator
        self.assumed_noise_mm = assumed_noise_mm
        self.evaluate_region = evaluate_region
        self.prior_floor = prior_floor
        self.min_spacing_mm = min_spacing_mm
        self.symmetric = symmetric
        self.exclude = exclude
        self.stabilisation = stabilisation
        self.region = region
        self.move_threshold_mm = move_threshold_mm

    @classmethod
    def from_noise(cls, noise: Sequence[Any], n_markers: int = 30, **params: Any) -> "RobustLayout":
        """A layout for the noise models a simulation uses (jitter, drift, misplacement; others ignored).

        ``noise`` holds noise models or their settings (``{"name": "jitter", "sigma_mm": 0.3}``);
        settings are built through the ``mocaptools.noise`` registry (defaults filled, values checked),
        so the layout floor does not import the capture floor.
        """
        kw: dict[str, Any] = {"jitter_mm": 0.0, "misplacement_mm": 0.0, "drift_mm": 0.0}
        for m in noise:
            s = _noise_settings(m)
            if s["name"] == "jitter":
                kw["jitter_mm"] = float(np.hypot(kw["jitter_mm"], s["sigma_mm"]))
            elif s["name"] == "drift":
                kw["drift_mm"] = float(np.hypot(kw["drift_mm"], s["sigma_mm"]))
            elif s["name"] == "misplacement":
                kw["misplacement_mm"] = float(s["sigma_mm"])
                kw["region_scale"] = dict(s["region_scale"])
        return cls(n_markers, **(kw | params))

    def _validate(self) -> None:
        validate(self)
        if self.jitter_mm == 0 and self.drift_mm == 0 and self.misplacement_mm == 0:
            raise LayoutParameterError("RobustLayout: with no noise at all (jitter, drift and misplacement 0) every "
                                       "marker is exact; give some noise, or use GreedyLayout")
        for k, v in (self.region_scale or {}).items():
            if not NON_NEGATIVE.is_satisfied_by(v):
                raise LayoutParameterError(f"The 'region_scale[{k!r}]' parameter of RobustLayout must be {NON_NEGATIVE}. "
                                           f"Got {v!r} instead.")

    def fit(self, rigs: Any, roms: Any = None, *, progress: Progress | None = None) -> "RobustLayout":
        """Choose the markers on one rig, or on several actors (their expected errors summed).

        ``roms`` (Curves or (N, L) weights, one per rig) give the prior and
        the weight moments (``prior="rom"``, the default, needs them).
        """
        rigs, weights = self._setup(rigs, roms)
        picker = self._picker(rigs[0])
        table = _default_scales() if self.region_scale is None else dict(self.region_scale)
        white = float(self.jitter_mm) ** 2 + float(self.drift_mm) ** 2
        models, blocks, noises = [], [], []
        s2 = assumed_variance(self.jitter_mm, self.drift_mm, self.misplacement_mm, self.assumed_noise_mm)
        for rig, W in zip(rigs, weights):
            em = _ErrorModel(rig, W, evaluate_region=self.evaluate_region, prior_floor=float(self.prior_floor),
                             estimator=self.estimator)
            em.s2 = s2
            frames, grads = skin_gradients(rig, self.candidates_)
            mis = (float(self.misplacement_mm) * region_scales(rig, self.candidates_, table)) ** 2
            U = (rig.deltas[:, self.candidates_].astype(np.float64) * 1e3).transpose(1, 2, 0)  # (n, 3, L)
            if self.stabilisation_markers_:
                _observe_points(em, rig, Layout(self.stabilisation_markers_), white,
                                float(self.misplacement_mm), table)
            models.append(em)
            blocks.append(U)
            noises.append(em.noise(frames, grads, white, mis))
        self.prior_rms_mm_ = float(np.sqrt(np.mean([m.mse for m in models])))
        crit = _ExpectedError(models, blocks, noises)
        picks, gains = select(picker, self._n_free, crit, method=self._method, progress=progress)
        path = crit.path
        self.gains_ = np.array(gains)
        self.expected_rms_path_ = np.array(path)
        self.expected_rms_mm_ = path[-1] if path else self.prior_rms_mm_
        self._finish(rigs, picker, picks, roms, {"jitter_mm": self.jitter_mm, "misplacement_mm": self.misplacement_mm,
                                                 "drift_mm": self.drift_mm, "expected_rms_mm": self.expected_rms_mm_})
        return self


class _ExpectedError:
    """Robust criterion: decrease of the expected mean squared vertex error, averaged over rigs."""

    def __init__(self, models: list[_ErrorModel], blocks: list[np.ndarray], noises: list[np.ndarray]) -> None:
        self.models, self.blocks, self.noises = models, blocks, noises
        self.path: list[float] = []

    def score(self, idx: np.ndarray, partner: np.ndarray) -> np.ndarray:
        total = sum(em.gains(U, N, idx, partner) for em, U, N in zip(self.models, self.blocks, self.noises))
        return per_marker(total, idx, partner) / len(self.models)

    def update(self, units: list[int]) -> None:
        for em, U, N in zip(self.models, self.blocks, self.noises):
            em.observe(U[units], N[units])
        self.path.append(float(np.sqrt(np.mean([m.mse for m in self.models]))))


def _noise_settings(model: Any) -> dict[str, Any]:
    """The recorded settings of a noise model, or of the model its settings dict names (defaults filled)."""
    if not isinstance(model, Mapping):
        return model.settings()
    from .. import registry
    from ..errors import ConfigError

    params = dict(model)
    name = params.pop("name", None)
    if not name:
        raise ConfigError(f"noise settings {dict(model)!r} have no 'name'")
    try:
        return registry.get("mocaptools.noise", name)(**params).settings()
    except TypeError as exc:
        raise ConfigError(f"noise {name!r}: {exc}") from None


def assumed_variance(jitter_mm: float, drift_mm: float, misplacement_mm: float, assumed_noise_mm: float | None) -> float:
    """Noise variance (mm² per axis) an isotropic estimator assumes: given, or the per-axis variance of the noise
    model's white part plus a tangent offset of ``misplacement_mm`` per tangent axis (2/3 of it per axis)."""
    if assumed_noise_mm is not None:
        return float(assumed_noise_mm) ** 2
    return float(jitter_mm) ** 2 + float(drift_mm) ** 2 + 2.0 / 3.0 * float(misplacement_mm) ** 2 or 1e-6


def _observe_points(em: _ErrorModel, rig, layout: Layout, white: float, misplacement_mm: float,
                    table: Mapping[str, float]) -> None:
    frames, grads = point_gradients(rig, layout.triangles, layout.barycentric)
    scales = region_scales(rig, rig.triangles[layout.triangles, np.argmax(layout.barycentric, axis=1)], table)
    _, D = layout.point_rig(rig)
    U = (D.astype(np.float64) * 1e3).transpose(1, 2, 0)
    em.observe(U, em.noise(frames, grads, white, (misplacement_mm * scales) ** 2))


def expected_error(rig, layout: Layout, rom: Any = None, *, jitter_mm: float = 0.5, misplacement_mm: float = 2.0,
                   drift_mm: float = 0.0, region_scale: Mapping[str, float] | None = None, prior: str = "rom",
                   estimator: str = "isotropic", assumed_noise_mm: float | None = None,
                   evaluate_region: str | None = "face", prior_floor: float = 1e-3) -> float:
    """Expected vertex RMS (mm) of the ``estimator`` for ``layout`` on ``rig`` under the noise model.

    The criterion :class:`RobustLayout` minimises, for any layout (markers
    anywhere on the surface): compare methods on it before simulating.
    """
    if prior not in ("rom", "identity"):
        raise LayoutParameterError(f"The 'prior' parameter of expected_error must be one of ['rom', 'identity']. Got {prior!r} instead.")
    if prior == "rom" and rom is None:
        raise LayoutError("expected_error(prior='rom') needs ROM curves")
    rig = as_rig_list(rig)[0]
    W = rom_weights([rig], rom)[0] if prior == "rom" else None
    if estimator not in ESTIMATORS:
        raise LayoutParameterError(f"The 'estimator' parameter of expected_error must be one of {list(ESTIMATORS)}. Got {estimator!r} instead.")
    em = _ErrorModel(rig, W, evaluate_region=evaluate_region, prior_floor=prior_floor, estimator=estimator)
    em.s2 = assumed_variance(jitter_mm, drift_mm, misplacement_mm, assumed_noise_mm)
    table = _default_scales() if region_scale is None else dict(region_scale)
    _observe_points(em, rig, layout, float(jitter_mm) ** 2 + float(drift_mm) ** 2, float(misplacement_mm), table)
    return float(np.sqrt(em.mse))


__all__ = ["RobustLayout", "expected_error", "point_gradients", "region_scales", "skin_gradients"]
