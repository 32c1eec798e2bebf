"""Compiled loops of the smoothed solve: its ADMM W-step's many pentadiagonal systems side by side, its steps.

The W-step of :func:`mocaptools.solve.qp.smooth_box_qp` solves L systems
``(D₂ᵀD₂ + h_l I) x_l = t_l`` of N frames each, every iteration. LAPACK's
banded solve (``?pbtrs``) runs them as one chain of N·L rows, each waiting
for the one before: 2.2 ms for a window of 2,028 frames × 53 shapes, most
of an iteration. Here the recurrences run frame by frame with the L systems
in the inner loop, which the compiler vectorises across systems: 0.19 ms,
the same answer to rounding (numba compiles the loop once and caches it on
disk). The factors are computed the same way, side by side (LAPACK's banded
Cholesky of the N·L chain: 5 to 10 ms a window, as much as ten iterations).
The exact polish's band (the coupled system restricted to the free
weights) is filled by one compiled loop too, and the rest of an ADMM step
(relaxation, projection on the box, dual update and the residuals' norms)
is one pass over the window instead of a dozen numpy passes (0.34 → 0.17 ms).
"""

from __future__ import annotations

import numpy as np

from ..errors import SolveError


def _substitute(a0: np.ndarray, a1: np.ndarray, dinv: np.ndarray, b: np.ndarray) -> None:  # pragma: no cover
    """``b ← (UᵀU)⁻¹ b`` in place for the upper band factors of every column: ``U[j, j] = 1 / dinv[j]``,
    ``U[j − 1, j] = a1[j]``, ``U[j − 2, j] = a0[j]`` (rows are frames, columns the independent systems)."""
    N, L = b.shape
    if N == 0:
        return
    for l in range(L):
        b[0, l] = b[0, l] * dinv[0, l]
    if N > 1:
        for l in range(L):
            b[1, l] = (b[1, l] - a1[1, l] * b[0, l]) * dinv[1, l]
    for j in range(2, N):
        for l in range(L):
            b[j, l] = (b[j, l] - a1[j, l] * b[j - 1, l] - a0[j, l] * b[j - 2, l]) * dinv[j, l]
    for l in range(L):
        b[N - 1, l] = b[N - 1, l] * dinv[N - 1, l]
    if N > 1:
        for l in range(L):
            b[N - 2, l] = (b[N - 2, l] - a1[N - 1, l] * b[N - 1, l]) * dinv[N - 2, l]
    for j in range(N - 3, -1, -1):
        for l in range(L):
            b[j, l] = (b[j, l] - a1[j + 1, l] * b[j + 1, l] - a0[j + 2, l] * b[j + 2, l]) * dinv[j, l]


def _factor(d0, d1, d2, shift, a0, a1, dinv) -> bool:  # pragma: no cover
    """Cholesky ``UᵀU = D₂ᵀD₂ + diag(shift_l)`` of every column side by side, in :func:`_substitute`'s storage
    (``D₂ᵀD₂``'s diagonals ``d0`` (N), ``d1`` (N − 1), ``d2`` (N − 2)); False if a pivot is not positive."""
    N, L = a0.shape
    for j in range(N):
        for l in range(L):
            u0 = d2[j - 2] * dinv[j - 2, l] if j >= 2 else 0.0
            u1 = (d1[j - 1] - (a1[j - 1, l] * u0 if j >= 2 else 0.0)) * dinv[j - 1, l] if j >= 1 else 0.0
            p = d0[j] + shift[l] - u0 * u0 - u1 * u1
            if not p > 0.0:
                return False
            a0[j, l], a1[j, l], dinv[j, l] = u0, u1, 1.0 / np.sqrt(p)
    return True


def _fill_band(H, lam, free, pos, d0, d1, d2, u, ab) -> None:  # pragma: no cover
    """The upper band ``ab`` (u + 1, n_free) of ``I⊗H + D₂ᵀD₂⊗diag(λ)`` restricted to the ``free`` variables,
    ordered frame by frame (``pos``: each free variable's rank): within a frame ``H`` plus ``λ_l (D₂ᵀD₂)_nn``
    on the diagonal, across frames ``λ_l (D₂ᵀD₂)_{n,n+k}`` between a shape and itself, k = 1, 2."""
    N, L = free.shape
    diag = (d0, d1, d2)
    for n in range(N):
        for b in range(L):
            if not free[n, b]:
                continue
            c = pos[n, b]
            for a in range(b + 1):
                if free[n, a]:
                    ab[u + pos[n, a] - c, c] = H[a, b]
            ab[u, c] += lam[b] * d0[n]
            for k in (1, 2):
                if n >= k and free[n - k, b]:
                    ab[u + pos[n - k, b] - c, c] = lam[b] * diag[k][n - k]


def _relax_project(Wa, Z, U, F, Zn, D, G, los, his, alpha, residual, sums) -> None:  # pragma: no cover
    """One ADMM step after the W-step, in one pass (see :func:`mocaptools.solve.qp._admm_iterations`).

    From ``Wa`` = α·W, ``Z`` and ``U``: the image ``F = U + Wa + (1 − α)Z``,
    its projection ``Zn`` on the box, ``U ← F − Zn``, the next W-step's input
    ``D = Zn − U`` and, with ``residual``, the fixed-point residual
    ``G = Wa − αZ``; ``sums`` gets ‖Wa − αZn‖², ‖Zn − Z‖², ‖Wa‖², ‖Zn‖²,
    ‖F − Zn‖² and ‖G‖² (in float64).
    """
    N, L = Wa.shape
    keep = 1.0 - alpha
    p2 = d2 = w2 = z2 = u2 = g2 = 0.0
    for n in range(N):
        for l in range(L):
            wa, z = Wa[n, l], Z[n, l]
            f = U[n, l] + wa + keep * z
            zn = min(max(f, los[l]), his[l])
            u = f - zn
            F[n, l], Zn[n, l], U[n, l], D[n, l] = f, zn, u, zn - u
            e, dz = wa - alpha * zn, zn - z
            p2 += e * e
            d2 += dz * dz
            w2 += wa * wa
            z2 += zn * zn
            u2 += u * u
            if residual:
                g = wa - alpha * z
                G[n, l] = g
                g2 += g * g
    sums[0], sums[1], sums[2], sums[3], sums[4], sums[5] = p2, d2, w2, z2, u2, g2


def relax_project(Wa, Z, U, F, Zn, D, G, los, his, alpha: float, residual: bool, sums: np.ndarray) -> None:
    """:func:`_relax_project`, compiled (its sums reassociated, so that they vectorise)."""
    _jit(_relax_project, fastmath={"reassoc", "contract"})(Wa, Z, U, F, Zn, D, G, los, his, alpha, residual, sums)


_COMPILED: dict = {}


def _jit(fn, **options):
    """``fn`` compiled by numba (imported here, at the first solve: it costs 0.1 s to import)."""
    if fn not in _COMPILED:
        import numba

        _COMPILED[fn] = numba.njit(cache=True, nogil=True, **options)(fn)
    return _COMPILED[fn]


def band_of_free(H: np.ndarray, lam: np.ndarray, free: np.ndarray,
                 diags: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """The upper band (LAPACK's storage) of the coupled normal matrix restricted to the ``free`` variables (N, L),
    frame-major: a frame couples to ±2 frames, so the bandwidth is about twice a frame's free variables."""
    N, L = free.shape
    pos = (np.cumsum(free.ravel()).reshape(N, L) - 1).astype(np.int64)  # rank of each free variable, frame-major
    u = int(max(free.sum(1).max(initial=1) - 1, 0))
    for k in (1, 2):
        both = free[:-k] & free[k:]
        if both.any():
            u = max(u, int((pos[k:] - pos[:-k])[both].max()))
    ab = np.zeros((u + 1, int(free.sum())), order="F")  # LAPACK's order: factorised in place, not copied
    _jit(_fill_band)(*(np.ascontiguousarray(a, dtype=np.float64) for a in (H, lam)), np.ascontiguousarray(free), pos,
                     *(np.ascontiguousarray(d, dtype=np.float64) for d in diags), u, ab)
    return ab


def prepare() -> None:
    """Compile every kernel (or load it from numba's cache) for both precisions now, e.g. before a session forks
    its workers: they then share one copy of numba, LLVM and the code (about 100 MB a process otherwise)."""
    fac = PentaFactor(tuple(np.ones(k) for k in (3, 2, 1)), np.ones(2))
    for dtype in (np.float32, np.float64):
        fac.solve(np.ones((3, 2), dtype=dtype))
        a = [np.ones((3, 2), dtype=dtype) for _ in range(7)]
        relax_project(*a, np.zeros(2, dtype=dtype), np.ones(2, dtype=dtype), 0.5, True, np.empty(6))
    band_of_free(np.eye(2), np.ones(2), np.ones((3, 2), dtype=bool), (np.ones(3), np.ones(2), np.ones(1)))


class PentaFactor:
    """Cholesky factors of ``D₂ᵀD₂ + diag(shift_l)`` (N frames) for every column ``l``, frame-major."""

    def __init__(self, diags: tuple[np.ndarray, np.ndarray, np.ndarray], shift: np.ndarray) -> None:
        d0, d1, d2 = (np.ascontiguousarray(d, dtype=np.float64) for d in diags)
        N, L = len(d0), len(shift)
        self.a0, self.a1, self.dinv = (np.empty((N, L)) for _ in range(3))
        if not _jit(_factor)(d0, d1, d2, np.ascontiguousarray(shift, dtype=np.float64), self.a0, self.a1, self.dinv):
            raise SolveError("the smoothed solve's banded system is not positive definite")
        self._cast: dict = {}

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``b`` (N, L), C-ordered, float32 or float64, overwritten with the solutions and returned."""
        key = b.dtype
        if key not in self._cast:
            self._cast[key] = tuple(a.astype(key) for a in (self.a0, self.a1, self.dinv))
        _jit(_substitute)(*self._cast[key], b)
        return b


__all__ = ["PentaFactor", "band_of_free", "prepare", "relax_project"]
