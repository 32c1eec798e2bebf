"""Box-constrained quadratic programs for many frames at once.

The rig-aware solvers minimise, for every frame n,
``½ w_nᵀ H_n w_n − r_nᵀ w_n`` subject to ``lo ≤ w_n ≤ hi`` (bounded least
squares in normal-equation form), optionally coupled over time by a
second-difference penalty ``½ Σ_l λ_l ‖D₂ w_{:,l}‖²``.

Both are solved exactly by block principal pivoting (Júdice & Pires 1994;
Kim & Park 2011 for many right-hand sides): guess which weights sit on a
bound, solve the linear system of the others, swap every weight that breaks
the optimality (KKT) conditions, repeat; after three swaps without progress
only one weight is swapped (Murty's rule), which guarantees termination.

- :func:`box_qp`: frames independent. All unfinished frames are solved
  together by one batched LAPACK call per iteration (no per-frame Python
  work); a shared ``H`` or one per frame (missing markers).
- :func:`smooth_box_qp`: frames coupled. The free-variable system, ordered
  frame by frame, is banded (a frame couples to ±2 frames); it is solved by
  a banded Cholesky factorisation, O(N·L·(2L)²).
"""

from __future__ import annotations

import numpy as np
from scipy import linalg

from ..errors import SolveError

FREE, LOW, UP = 0, 1, 2
#: Swaps of all infeasible variables allowed without progress before Murty's single swaps.
BACKUPS = 3
#: Frames per batched solve (bounds the (frames, L, L) temporary).
CHUNK = 512


def _bounds(lo, hi, L: int) -> tuple[np.ndarray, np.ndarray]:
    lo = np.broadcast_to(np.asarray(-np.inf if lo is None else lo, dtype=np.float64), (L,)).copy()
    hi = np.broadcast_to(np.asarray(np.inf if hi is None else hi, dtype=np.float64), (L,)).copy()
    if (lo > hi).any():
        raise SolveError(f"lower bounds exceed upper bounds for weights {np.flatnonzero(lo > hi)[:5].tolist()}")
    return lo, hi


def _initial_state(W: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.where(W <= lo, LOW, np.where(W >= hi, UP, FREE)).astype(np.int8)


def _bound_values(state: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.where(state == LOW, lo, np.where(state == UP, hi, 0.0))


def _infeasible(state, W, G, lo, hi, tol_w, tol_g) -> np.ndarray:
    """Variables breaking the KKT conditions: free outside the box, or bound with the wrong gradient sign."""
    free = state == FREE
    return (
        (free & ((W < lo - tol_w) | (W > hi + tol_w)))
        | ((state == LOW) & (G < -tol_g))
        | ((state == UP) & (G > tol_g))
    )


def _swap(state, W, lo, hi, mask) -> np.ndarray:
    """Exchange the masked variables between the free and the bound sets."""
    new = state.copy()
    free = state == FREE
    new[mask & free & (W < lo)] = LOW
    new[mask & free & (W > hi)] = UP
    new[mask & ~free] = FREE
    return new


def _last_true(mask: np.ndarray) -> np.ndarray:
    """Keep only the last True of every row (Murty's rule: the largest infeasible index)."""
    out = np.zeros_like(mask)
    rows = np.flatnonzero(mask.any(1))
    cols = mask.shape[1] - 1 - np.argmax(mask[rows, ::-1], axis=1)
    out[rows, cols] = True
    return out


def _tolerances(H: np.ndarray, R: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[float, float]:
    span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    tol_w = 1e-10 * float(span.max()) if span.size else 1e-10
    scale = float(np.abs(R).max(initial=0.0)) + float(np.abs(H).max(initial=0.0)) * float(
        np.abs(np.where(np.isfinite(lo), lo, 0)).max(initial=1.0) + np.abs(np.where(np.isfinite(hi), hi, 0)).max(initial=1.0)
    )
    return tol_w, 1e-10 * max(scale, 1e-300)


def _solve_free_dense(H: np.ndarray, R: np.ndarray, state: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Minimiser over the free variables with the others at their bounds, frames batched."""
    n, L = R.shape
    out = np.empty((n, L))
    eye = np.eye(L)
    for s in range(0, n, CHUNK):
        S = state[s : s + CHUNK]
        Hs = H if H.ndim == 2 else H[s : s + CHUNK]
        f = S == FREE
        Wb = _bound_values(S, lo, hi)
        rhs = R[s : s + CHUNK] - (Wb @ Hs if H.ndim == 2 else np.einsum("nij,nj->ni", Hs, Wb))
        M = Hs * (f[:, :, None] & f[:, None, :])
        M += eye * (~f)[:, :, None]
        x = np.linalg.solve(M, np.where(f, rhs, 0.0)[..., None])[..., 0]
        out[s : s + CHUNK] = np.where(f, x, Wb)
    return out


def _grad_dense(H: np.ndarray, W: np.ndarray, R: np.ndarray) -> np.ndarray:
    return (W @ H if H.ndim == 2 else np.einsum("nij,nj->ni", H, W)) - R


def box_qp(
    H: np.ndarray, R: np.ndarray, lo=0.0, hi=1.0, *, max_iter: int | None = None
) -> np.ndarray:
    """Solve ``min ½wᵀHw − rᵀw, lo ≤ w ≤ hi`` for every row r of ``R``.

    Parameters
    ----------
    H : array of shape (L, L) or (N, L, L)
        Symmetric positive definite (shared, or one per frame).
    R : array of shape (N, L)
    lo, hi : float or array of shape (L,)
        Bounds (None or ±inf for none).

    Returns
    -------
    W : array of shape (N, L)
    """
    R = np.atleast_2d(np.asarray(R, dtype=np.float64))
    H = np.asarray(H, dtype=np.float64)
    N, L = R.shape
    lo, hi = _bounds(lo, hi, L)
    if H.ndim == 2:
        try:
            W = linalg.cho_solve(linalg.cho_factor(H), R.T).T
        except linalg.LinAlgError:
            raise SolveError("the solver's normal matrix is not positive definite; add a Tikhonov penalty (alpha > 0)") from None
    else:
        W = np.linalg.solve(H, R[..., None])[..., 0]
    out = np.clip(W, lo, hi)
    if not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        return W
    tol_w, tol_g = _tolerances(H, R, lo, hi)
    state = _initial_state(W, lo, hi)
    todo = np.arange(N)
    best = np.full(N, L + 1)
    backup = np.full(N, BACKUPS)
    for _ in range(max_iter or 10 * L + 10):
        Hs = H if H.ndim == 2 else H[todo]
        Rs = R[todo]
        S = state[todo]
        Wn = _solve_free_dense(Hs, Rs, S, lo, hi)
        bad = _infeasible(S, Wn, _grad_dense(Hs, Wn, Rs), lo, hi, tol_w, tol_g)
        n_bad = bad.sum(1)
        done = n_bad == 0
        out[todo[done]] = Wn[done]
        keep = ~done
        todo, S, Wn, bad, n_bad = todo[keep], S[keep], Wn[keep], bad[keep], n_bad[keep]
        if not todo.size:
            return out
        b, p = best[todo], backup[todo]
        better = n_bad < b
        use_all = better | (p > 0)
        best[todo] = np.where(better, n_bad, b)
        backup[todo] = np.where(better, BACKUPS, np.where(use_all, p - 1, p))
        mask = np.where(use_all[:, None], bad, _last_true(bad))
        state[todo] = _swap(S, Wn, lo, hi, mask)
    out[todo] = _fallback(H, R, todo, lo, hi)
    return out


def _fallback(H: np.ndarray, R: np.ndarray, rows: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Frames where pivoting did not settle (degenerate ties): scipy's bounded least squares, one by one."""
    from scipy.optimize import lsq_linear

    out = np.empty((rows.size, R.shape[1]))
    for i, n in enumerate(rows):
        Hn = H if H.ndim == 2 else H[n]
        U = linalg.cholesky(Hn)
        target = linalg.solve_triangular(U, R[n], trans="T")
        out[i] = lsq_linear(U, target, bounds=(lo, hi), method="bvls", tol=1e-12).x
    return out


# -- frames coupled by a second-difference penalty -------------------------------


def second_difference_gram(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Diagonals (main, +1, +2) of ``D₂ᵀD₂`` for ``n`` frames (zeros when n < 3)."""
    d0, d1, d2 = np.zeros(n), np.zeros(max(n - 1, 0)), np.zeros(max(n - 2, 0))
    for i in range(n - 2):
        c = (i, i + 1, i + 2)
        w = (1.0, -2.0, 1.0)
        for a in range(3):
            d0[c[a]] += w[a] * w[a]
        d1[i] += w[0] * w[1]
        d1[i + 1] += w[1] * w[2]
        d2[i] += w[0] * w[2]
    return d0, d1, d2


def _dtd_apply(W: np.ndarray) -> np.ndarray:
    """``D₂ᵀ D₂ W`` column by column (frames along axis 0)."""
    out = np.zeros_like(W)
    if W.shape[0] < 3:
        return out
    d = W[:-2] - 2.0 * W[1:-1] + W[2:]
    out[:-2] += d
    out[1:-1] -= 2.0 * d
    out[2:] += d
    return out


def _matvec(H: np.ndarray, lam: np.ndarray, W: np.ndarray) -> np.ndarray:
    return (W @ H if H.ndim == 2 else np.einsum("nij,nj->ni", H, W)) + _dtd_apply(W) * lam


def _banded_solver(H, lam, free, diags):
    """Cholesky factor of the coupled system restricted to the ``free`` variables (banded, frame-major)."""
    N, L = free.shape
    nf = int(free.sum())
    pos = np.cumsum(free.ravel()).reshape(N, L) - 1  # rank of each free variable, frame-major
    rows, cols, vals = [], [], []
    # within a frame: H (shared or per frame) plus λ_l · (D₂ᵀD₂)_nn on the diagonal
    ia, ib = np.triu_indices(L)
    n_idx, pair = np.nonzero(free[:, ia] & free[:, ib])
    a, b = ia[pair], ib[pair]
    hv = H[a, b] if H.ndim == 2 else H[n_idx, a, b]
    rows.append(pos[n_idx, a])
    cols.append(pos[n_idx, b])
    vals.append(hv + np.where(a == b, lam[a] * diags[0][n_idx], 0.0))
    # across frames: the same shape at n and n+k, k = 1, 2
    for k in (1, 2):
        n_idx, l_idx = np.nonzero(free[:-k] & free[k:])
        rows.append(pos[n_idx, l_idx])
        cols.append(pos[n_idx + k, l_idx])
        vals.append(lam[l_idx] * diags[k][n_idx])
    rows, cols, vals = (np.concatenate(x) for x in (rows, cols, vals))
    keep = vals != 0.0
    rows, cols, vals = rows[keep], cols[keep], vals[keep]
    u = int((cols - rows).max(initial=0))
    ab = np.zeros((u + 1, nf))
    ab[u + rows - cols, cols] = vals
    try:
        cb = linalg.cholesky_banded(ab, lower=False, check_finite=False)
    except linalg.LinAlgError:
        raise SolveError("the smoothed solve's normal matrix is not positive definite; add a Tikhonov penalty (alpha > 0)") from None
    return lambda rhs: linalg.cho_solve_banded((cb, False), rhs, check_finite=False)


def smooth_box_qp(
    H: np.ndarray, R: np.ndarray, lam, lo=0.0, hi=1.0, *, max_iter: int | None = None
) -> np.ndarray:
    """Solve ``min Σ_n (½w_nᵀH w_n − r_nᵀw_n) + ½ Σ_l λ_l ‖D₂ w_{:,l}‖², lo ≤ w ≤ hi``.

    Parameters
    ----------
    H : array of shape (L, L) or (N, L, L)
    R : array of shape (N, L)
    lam : float or array of shape (L,)
        Second-difference penalty per shape (≥ 0).
    lo, hi : float or array of shape (L,)

    Returns
    -------
    W : array of shape (N, L)
    """
    R = np.atleast_2d(np.asarray(R, dtype=np.float64))
    H = np.asarray(H, dtype=np.float64)
    N, L = R.shape
    lam = np.broadcast_to(np.asarray(lam, dtype=np.float64), (L,)).copy()
    if (lam < 0).any() or not np.isfinite(lam).all():
        raise SolveError("smoothing weights must be finite and >= 0")
    if N < 3 or not lam.any():
        return box_qp(H, R, lo, hi, max_iter=max_iter)
    lo, hi = _bounds(lo, hi, L)
    diags = second_difference_gram(N)
    dH = np.diagonal(H, axis1=-2, axis2=-1)
    diag = np.broadcast_to(dH, (N, L)) + lam * diags[0][:, None]
    W = np.zeros((N, L))
    W.ravel()[:] = _banded_solver(H, lam, np.ones((N, L), dtype=bool), diags)(R.ravel())
    if not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        return W
    # projected Newton (Bertsekas 1982): Newton on the free variables, scaled
    # gradient on the ε-active ones, Armijo search along the projection arc
    tol_w, tol_g = _tolerances(H, R, lo, hi)
    span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    W = np.clip(W, lo, hi)
    G = _matvec(H, lam, W) - R
    f = 0.5 * float((W * (G - R)).sum())
    steps = max_iter or 10 * L + 10
    for _ in range(steps):
        pg = W - np.clip(W - G, lo, hi)
        if np.abs(pg).max() <= tol_g * 10 or (np.abs(G[np.abs(pg) > 0]).max(initial=0.0) <= tol_g):
            return W
        eps = np.minimum(1e-3 * span, float(np.abs(pg).max()))
        active = ((W <= lo + eps) & (G > 0)) | ((W >= hi - eps) & (G < 0))
        free = ~active
        D = np.where(active, -G / diag, 0.0)
        if free.any():
            D[free] = -_banded_solver(H, lam, free, diags)(G[free])
        step = 1.0
        for _ls in range(40):
            Wn = np.clip(W + step * D, lo, hi)
            Gn = _matvec(H, lam, Wn) - R
            fn = 0.5 * float((Wn * (Gn - R)).sum())
            want = 1e-4 * (-step * float((G[free] * D[free]).sum()) + float((G[active] * (W - Wn)[active]).sum()))
            if f - fn >= want:
                break
            step *= 0.5
        else:
            return W
        W, G, f = Wn, Gn, fn
    raise SolveError(f"smoothed bounded solve did not converge in {steps} projected Newton steps")
