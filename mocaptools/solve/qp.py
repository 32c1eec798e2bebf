"""Box-constrained quadratic programs for many frames at once.

The rig-aware solvers minimise, for every frame n,
``½ w_nᵀ H_n w_n − r_nᵀ w_n`` subject to ``lo ≤ w_n ≤ hi`` (bounded least
squares in normal-equation form), optionally coupled over time by a
second-difference penalty ``½ Σ_l λ_l ‖D₂ w_{:,l}‖²``.

- :func:`box_qp`: frames independent, solved exactly by block principal
  pivoting (Júdice & Pires 1994; Kim & Park 2011 for many right-hand
  sides): guess which weights sit on a bound, solve the linear system of the
  others, swap every weight that breaks the optimality (KKT) conditions,
  repeat; after three swaps without progress only one weight is swapped
  (Murty's rule). Frames that have not settled after ten swaps
  (ill-conditioned ``H``: fewer markers than shapes, where pivoting cycles)
  finish with a primal active-set method started from their best guess:
  every step lowers the objective and changes one bound, so it settles in
  about as many steps as the guess has wrong bounds. All unfinished frames
  are solved together by one batched LAPACK call per iteration (no
  per-frame Python work), with a shared ``H`` or one per frame (missing
  markers).
- :func:`smooth_box_qp`: frames coupled. ADMM with an exact W-step (the L
  eigen-components of H decouple into pentadiagonal systems in time,
  factorised once per penalty and solved side by side,
  :mod:`mocaptools.solve.banded`; Anderson-accelerated from a warm
  start) finds the bound set cheaply; then
  pivoting steps with the exact banded solve of the free variables (ordered
  frame by frame, a frame couples to ±2 frames: a banded Cholesky
  factorisation, O(N·L·(2L)²)) make the answer exact when they settle.
  Otherwise the answer is the best feasible point found, within the ADMM
  tolerance (weights accurate to about 1e-5 on a face take).
"""

from __future__ import annotations

import functools

import numpy as np
from scipy import linalg

from ..errors import SolveError
from ..linalg import blas_threads
from .banded import PentaFactor, band_of_free, relax_project

FREE, LOW, UP = 0, 1, 2
#: Swaps of all infeasible variables allowed without progress before Murty's single swaps.
BACKUPS = 3
#: Block-pivoting iterations before unsettled frames switch to the primal active-set method.
PIVOT_ITER = 10
#: Frames per batched solve (bounds the (frames, L, L) temporary).
CHUNK = 512
#: ADMM over-relaxation (Eckstein & Bertsekas; 1.5–1.8 is the usual range).
RELAX = 1.6


def single_blas(func):
    """Run with one BLAS thread: these solvers issue many small products, which
    threaded BLAS slows down several-fold on a busy machine."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with blas_threads(1):
            return func(*args, **kwargs)

    return wrapper


def _system(H, R) -> tuple[np.ndarray, np.ndarray]:
    """The normal matrix and right-hand sides as float64, ``R`` as (N, L) even for one frame."""
    return np.asarray(H, dtype=np.float64), np.atleast_2d(np.asarray(R, dtype=np.float64))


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
    if H.ndim == 2:
        return _solve_free_shared(H, R, state, lo, hi)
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


def _solve_free_shared(H: np.ndarray, R: np.ndarray, state: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """:func:`_solve_free_dense` for one ``H`` shared by every frame: the smaller of two exact m × m systems per frame.

    A frame with m free weights needs an m × m system, not the L × L one
    with the bound rows masked out; a face take has about half its shapes at
    zero, so each factorisation costs a fifth to an eighth. Where fewer
    weights are bound than free (and ``H`` is well conditioned, so that its
    inverse is accurate), the bound block of ``P = H⁻¹`` gives the answer
    instead: with ``g`` the bound weights' gradients, ``w = P(r + g)`` and
    ``w_B = v_B`` make ``P_BB g = v_B − (P r)_B``, a system of the bound
    count (:data:`COMPLEMENT_COND`). Frames are grouped by system size.
    (Grouping frames by their free set instead finds nothing to share on a
    face take: with 53 shapes nearly every frame has its own.)
    """
    n, L = R.shape
    f = state == FREE
    Wb = _bound_values(state, lo, hi)
    m = f.sum(1)
    out = Wb.copy()
    P = _inverse(H) if (L - m < m).any() else None
    comp = (L - m < m) if P is not None else np.zeros(n, dtype=bool)
    if (~comp).any():
        rows_f = np.flatnonzero(~comp)
        rhs = R[rows_f] - Wb[rows_f] @ H
        mf = m[rows_f]
        order = np.argsort(~f[rows_f], axis=1, kind="stable")  # the free indices first, in increasing order
        for size in np.unique(mf):
            if size == 0:
                continue
            sel = np.flatnonzero(mf == size)
            if size == L:
                out[rows_f[sel]] = linalg.cho_solve(linalg.cho_factor(H, check_finite=False), rhs[sel].T,
                                                    check_finite=False).T
                continue
            for s in range(0, sel.size, CHUNK):
                q = sel[s : s + CHUNK]
                ii = order[q, :size]
                x = np.linalg.solve(_submatrices(H, ii), np.take_along_axis(rhs[q], ii, axis=1)[..., None])
                out[rows_f[q][:, None], ii] = x[..., 0]
    if comp.any():
        rows_c = np.flatnonzero(comp)
        Pr = R[rows_c] @ P
        nb = L - m[rows_c]
        order = np.argsort(f[rows_c], axis=1, kind="stable")  # the bound indices first
        for size in np.unique(nb):
            sel = np.flatnonzero(nb == size)
            if size == 0:
                out[rows_c[sel]] = Pr[sel]
                continue
            for s in range(0, sel.size, CHUNK):
                q = sel[s : s + CHUNK]
                jj = order[q, :size]
                r = rows_c[q]
                g = np.linalg.solve(_submatrices(P, jj),
                                    (np.take_along_axis(Wb[r], jj, axis=1) - np.take_along_axis(Pr[q], jj, axis=1))[..., None])
                G = np.zeros((q.size, L))
                at = np.arange(q.size)[:, None]
                G[at, jj] = g[..., 0]
                w = Pr[q] + G @ P  # P is symmetric: P g for every frame in one product
                w[at, jj] = Wb[r][at, jj]
                out[r] = w
    return out


def _submatrices(H: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``H[idx_n][:, idx_n]`` for every row ``idx_n`` of ``idx`` (n, m): one ``take`` of flat indices (2–3× faster
    than indexing with three broadcast index arrays, whose cost matched the solve's)."""
    L = H.shape[0]
    return H.ravel().take(idx[:, :, None] * L + idx[:, None, :])


#: Largest condition number of a shared ``H`` whose inverse solves the frames with fewer bound than free weights.
COMPLEMENT_COND = 1e7


def _inverse(H: np.ndarray) -> np.ndarray | None:
    """``H⁻¹`` when ``H`` is well conditioned enough (:data:`COMPLEMENT_COND`) for its inverse to be accurate, else None."""
    ev = np.linalg.eigvalsh(H)
    if not ev[0] > 0 or ev[-1] / ev[0] > COMPLEMENT_COND:
        return None
    return linalg.cho_solve(linalg.cho_factor(H, check_finite=False), np.eye(H.shape[0]), check_finite=False)


def _grad_dense(H: np.ndarray, W: np.ndarray, R: np.ndarray) -> np.ndarray:
    return (W @ H if H.ndim == 2 else np.einsum("nij,nj->ni", H, W)) - R


@single_blas
def box_qp(
    H: np.ndarray, R: np.ndarray, lo=0.0, hi=1.0, *, max_iter: int | None = None, W0: np.ndarray | None = None
) -> np.ndarray:
    """Solve ``min ½wᵀHw − rᵀw, lo ≤ w ≤ hi`` for every row r of ``R``.

    Parameters
    ----------
    H : array of shape (L, L) or (N, L, L)
        Symmetric positive definite (shared, or one per frame).
    R : array of shape (N, L)
    lo, hi : float or array of shape (L,)
        Bounds (None or ±inf for none).
    max_iter : int, optional
        Active-set steps allowed per frame after pivoting (default 10·L + 10);
        frames still unsettled then (degenerate ties) are solved one by one
        with scipy's bounded least squares.
    W0 : array of shape (N, L), optional
        A guess (the answer to nearby right-hand sides: the previous refit of
        the same frames): its bound set starts the pivoting, which then
        settles in one or two steps instead of five or six.

    Returns
    -------
    W : array of shape (N, L)
    """
    H, R = _system(H, R)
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
    if W0 is None and H.ndim == 2:
        W0 = _admm_start(H, R, W, lo, hi)
    state = _initial_state(W if W0 is None else np.asarray(W0, dtype=np.float64).reshape(N, L), lo, hi)
    best_state = state.copy()
    todo = np.arange(N)
    best = np.full(N, L + 1)
    backup = np.full(N, BACKUPS)
    for _ in range(PIVOT_ITER):
        Hs = H if H.ndim == 2 else H[todo]
        Rs = R[todo]
        S = state[todo]
        Wn = _solve_free_dense(Hs, Rs, S, lo, hi)
        bad = _infeasible(S, Wn, _grad_dense(Hs, Wn, Rs), lo, hi, tol_w, tol_g)
        n_bad = bad.sum(1)
        done = n_bad == 0
        out[todo[done]] = Wn[done]
        b, p = best[todo], backup[todo]
        better = n_bad < b
        best_state[todo[better]] = S[better]
        keep = ~done
        todo, S, Wn, bad, n_bad = todo[keep], S[keep], Wn[keep], bad[keep], n_bad[keep]
        if not todo.size:
            return out
        b, p, better = b[keep], p[keep], better[keep]
        use_all = better | (p > 0)
        best[todo] = np.where(better, n_bad, b)
        backup[todo] = np.where(better, BACKUPS, np.where(use_all, p - 1, p))
        mask = np.where(use_all[:, None], bad, _last_true(bad))
        state[todo] = _swap(S, Wn, lo, hi, mask)
    Hs = H if H.ndim == 2 else H[todo]
    W, settled = _active_set(Hs, R[todo], best_state[todo], lo, hi, tol_g, max_iter or 10 * L + 10)
    out[todo[settled]] = W[settled]
    rest = todo[~settled]
    if rest.size:
        out[rest] = _fallback(H, R, rest, lo, hi)
    return out


#: ADMM steps whose bound set starts a cold pivoting (each one (N, L) × (L, L) product for all frames).
START_ITER = 15
#: Precision of those steps: only their bound set is used (pivoting then solves exactly), and single precision
#: halves the cost of each product.
START_DTYPE = np.float32


def _admm_start(H: np.ndarray, R: np.ndarray, W: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """A start for the pivoting of frames sharing a well-conditioned ``H``: :data:`START_ITER` ADMM steps.

    Pivoting from the unconstrained answer clipped to the box takes about
    four free-block solves per frame (per-frame LAPACK calls); a few ADMM
    steps (the shared ``(H + ρI)⁻¹``: one matrix product per step for every
    frame) guess most of the bound set, and pivoting from there takes about
    one and a half. The steps run on the Jacobi-scaled problem (``w = s u``,
    ``s = diag(H)^-½``, so the box stays a box), whose condition number is
    far smaller (about 10⁵ → 10³ on a face rig: ADMM's rate goes with its
    square root), with ρ = √(λmin λmax) of the scaled matrix, in
    :data:`START_DTYPE`. The answer is
    the same: pivoting ends only at the KKT point, unique for a positive
    definite ``H``. None where ``H`` is ill conditioned
    (:data:`COMPLEMENT_COND`; e.g. fewer marker coordinates than shapes):
    there many bound sets reach the optimum to the tolerance, and the start
    would pick another.
    """
    ev = np.linalg.eigvalsh(H)
    if not ev[0] > 0 or ev[-1] / ev[0] > COMPLEMENT_COND:
        return None
    s = 1.0 / np.sqrt(np.diag(H))
    ev, Q = np.linalg.eigh(H * s[:, None] * s[None, :])
    rho = float(np.sqrt(ev[0] * ev[-1]))
    M = (Q / (ev + rho)) @ Q.T * RELAX  # the relaxed W-step's operator
    f = START_DTYPE
    lo_s, hi_s = (lo / s).astype(f), (hi / s).astype(f)
    base = ((R * s) @ M).astype(f)  # the W-step's constant part
    M = (M * rho).astype(f)
    Z = np.clip(W / s, lo_s, hi_s).astype(f)
    U = np.zeros_like(Z)
    T, Wr = np.empty_like(Z), np.empty_like(Z)
    keep = f(1.0 - RELAX)
    for _ in range(START_ITER):  # in place: fresh (N, L) arrays cost as much as the product
        np.subtract(Z, U, out=T)
        np.matmul(T, M, out=Wr)
        Wr += base
        Z *= keep
        Wr += Z  # over-relaxed W-step
        U += Wr  # U + W, less the new Z below
        np.maximum(U, lo_s, out=Z)
        np.minimum(Z, hi_s, out=Z)
        U -= Z
    return Z.astype(np.float64) * s


def _active_set(H: np.ndarray, R: np.ndarray, state: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol_g: float,
                max_iter: int) -> tuple[np.ndarray, np.ndarray]:
    """Primal active-set method for the frames ``R``, started from the bound guess ``state``.

    From a feasible point, each step moves towards the minimiser over the
    free weights and stops at the first bound it meets (that weight becomes
    bound), or, once there, frees the bound weight whose gradient most
    breaks the optimality conditions. Returns the weights (the last feasible
    point for frames that did not settle) and which frames settled within
    ``max_iter`` steps.
    """
    n, L = R.shape
    W = np.clip(_solve_free_dense(H, R, state, lo, hi), lo, hi)
    state = _initial_state(W, lo, hi)
    out = W.copy()
    settled = np.zeros(n, dtype=bool)
    todo = np.arange(n)
    for _ in range(max_iter):
        Hs = H if H.ndim == 2 else H[todo]
        Rs, S, Wc = R[todo], state[todo], W[todo]
        P = _solve_free_dense(Hs, Rs, S, lo, hi) - Wc
        free = S == FREE
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(free & (P < 0), (lo - Wc) / P, np.where(free & (P > 0), (hi - Wc) / P, np.inf))
        j = np.argmin(t, axis=1)
        rows = np.arange(todo.size)
        tj = t[rows, j]
        blocked = tj < 1.0
        Wc = Wc + np.clip(np.where(blocked, tj, 1.0), 0.0, 1.0)[:, None] * P
        b = np.flatnonzero(blocked)
        to_low = P[b, j[b]] < 0
        S[b, j[b]] = np.where(to_low, LOW, UP)
        Wc[b, j[b]] = np.where(to_low, lo[j[b]], hi[j[b]])
        u = np.flatnonzero(~blocked)
        G = _grad_dense(Hs if H.ndim == 2 else Hs[u], Wc[u], Rs[u])
        viol = np.where(S[u] == LOW, -G, np.where(S[u] == UP, G, -np.inf))
        k = np.argmax(viol, axis=1)
        worst = viol[np.arange(u.size), k]
        fin = worst <= tol_g
        S[u[~fin], k[~fin]] = FREE
        W[todo], state[todo] = Wc, S
        done = u[fin]
        out[todo[done]] = Wc[done]
        settled[todo[done]] = True
        todo = np.delete(todo, done)
        if not todo.size:
            break
    out[todo] = W[todo]
    return out, settled


def _fallback(H: np.ndarray, R: np.ndarray, rows: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Frames where no method settled (degenerate ties): scipy's bounded least squares, one by one."""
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
    if n < 3:
        return np.zeros(n), np.zeros(max(n - 1, 0)), np.zeros(max(n - 2, 0))
    rows = np.ones(n - 2)  # each of the n - 2 rows (1, -2, 1) adds its products to the three diagonals
    return np.convolve(rows, [1.0, 4.0, 1.0]), np.convolve(rows, [-2.0, -2.0]), rows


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
    try:  # the band is not needed again: LAPACK may overwrite it
        cb = linalg.cholesky_banded(band_of_free(H, lam, free, diags), overwrite_ab=True, lower=False,
                                    check_finite=False)
    except linalg.LinAlgError:
        raise SolveError("the smoothed solve's normal matrix is not positive definite; add a Tikhonov penalty (alpha > 0)") from None
    return lambda rhs: linalg.cho_solve_banded((cb, False), rhs, check_finite=False)


def _objective(H, lam, R, W) -> float:
    return 0.5 * float((W * (_matvec(H, lam, W) - 2.0 * R)).sum())


#: Over-relaxation of the smoothed solve's ADMM (1 = none, < 2). 1.8 needs about a tenth fewer iterations than
#: 1.6 (:data:`RELAX`, the per-frame start's) for the same accuracy on a face take's windows; 1.9 needs more.
SMOOTH_RELAX = 1.8
#: Loosest tolerance whose ADMM iterations run in float32 before a float64 finish (float32 carries about 7 digits,
#: so from 1e-6 on it would stall short of the tolerance): the products and element-wise steps cost about half.
FLOAT32_TOL = 1e-5
#: Anderson acceleration's memory of the warm-started solves (residual differences; 0 = plain ADMM). Chosen on
#: the windows of the benchmark take's frames 0–8191: 3 needs 8 % more iterations than 5, 8 none fewer, and each
#: remembered difference costs two passes over a window's weights per iteration.
AA_MEMORY = 5
#: Largest growth of the fixed-point residual an accelerated point is kept with (same windows: 1, no growth, drops
#: useful points and needs 3 % more iterations; 4 needs the same as 2).
AA_SAFEGUARD = 2.0
#: Tikhonov regularisation of Anderson's least squares, relative to the mean diagonal of its Gram matrix (same
#: windows: 1e-8 to 1e-4 need the same iterations).
AA_REG = 1e-6


#: ADMM's starting ρ is this multiple of √(h_min · h_median), the eigenvalues of the scaled ``H`` (see
#: :func:`initial_rho`), within :data:`RHO_RANGE`.
RHO_SCALE = 5.0
RHO_RANGE = (0.05, 20.0)


def initial_rho(h: np.ndarray) -> float:
    """ADMM's starting penalty for the scaled problem whose ``H`` has the eigenvalues ``h`` (ascending).

    After the change of variables the smoothness penalty has unit scale and
    the W-step's curvature along eigen-component l is ``h_l`` plus
    ``D₂ᵀD₂``'s (0 to 16). ρ = 1 (that unit scale) suits well-conditioned
    windows, but where the rig leaves a direction nearly unobserved (few
    markers: h_min of 1e-4 to 1e-2) ADMM then needs 300 to 3,000 iterations
    while a ρ of 0.1 to 0.3 needs 100 to 900, and the residual balancing
    (a 10× imbalance) does not move ρ there. The geometric mean of the
    smallest and the median eigenvalue, times :data:`RHO_SCALE`, tracks the
    best ρ of {0.1, …, 2} on both kinds (the windows of the `paper` cells
    and of the benchmark session, docs/measurements.md): about 1 on a
    well-observed face, 0.1 to 0.5 with few markers.
    """
    return float(np.clip(RHO_SCALE * np.sqrt(max(float(h[0]), 0.0) * float(np.median(h))), *RHO_RANGE))


def _admm(H, lam, R, lo, hi, W0, *, tol: float, max_iter: int, dual_start: bool = False) -> np.ndarray:
    """ADMM on ``W = Z`` (Z in the box) with an exact W-step.

    With ``s_l = λ_l^{-1/2}`` and ``W = W′ diag(s)`` the penalty becomes
    ``½‖D₂W′‖²``; in the eigenbasis of ``diag(s) H diag(s)`` the W-step splits
    into L pentadiagonal systems ``(D₂ᵀD₂ + (h_l + ρ) I) x = t``, factorised
    once per ρ. ρ starts at :func:`initial_rho` and is rebalanced from the primal and dual residuals.
    ``dual_start``: the dual starts at the bound multipliers ``W0`` implies
    (:func:`_dual_start`), for a ``W0`` that is the answer to nearly the same
    problem; otherwise at 0. With ``tol ≥`` :data:`FLOAT32_TOL` the
    iterations run in float32 until they meet ``tol``, then go on in float64
    until they meet it there (one or two iterations on a face take): the
    answer passes the same float64 test as one computed in float64 throughout.
    A warm start (``dual_start``) is Anderson-accelerated
    (:func:`_admm_iterations`): a third fewer iterations on a face take's
    final solves. From a rough start (the EM's clipped means) the bound set
    changes for most of the iterations and acceleration saves about a tenth,
    less than its cost per iteration; it also makes the answer, within the
    same tolerance, depend more on the start.
    """
    N, L = R.shape
    sc = 1.0 / np.sqrt(lam)
    Hs = H * sc[:, None] * sc[None, :]
    los, his = lo / sc, hi / sc
    h, V = np.linalg.eigh(Hs)
    rho = initial_rho(h)
    Z = np.clip(W0 / sc, los, his)
    U = _dual_start(H, lam, R, Z * sc, Z, los, his, sc, rho) if dual_start else np.zeros((N, L))
    RV = (R * sc) @ V  # (N, L): the data's right-hand side in the eigenbasis
    done = 0
    factors: dict = {}  # the W-step's banded factors by ρ, shared by the two phases
    if tol >= FLOAT32_TOL and max_iter > 1:  # the float64 finish keeps at least one of the max_iter iterations
        Z, U, rho, done = _admm_iterations(h, V, RV, los, his, Z, U, rho, tol, max_iter - 1, np.float32, dual_start,
                                           factors)
    Z = _admm_iterations(h, V, RV, los, his, Z, U, rho, tol, max_iter - done, np.float64, dual_start, factors)[0]
    return Z * sc


def _admm_iterations(h, V, RV, los, his, Z, U, rho: float, tol: float, max_iter: int, dtype,
                     accelerate: bool = False, factors: dict | None = None):
    """ADMM's iterations in ``dtype`` from ``(Z, U, ρ)`` (scaled coordinates) until the residuals meet ``tol``.

    The iterations are relaxed Douglas–Rachford on ``s = Z + U`` (``Z`` its
    projection on the box, ``U`` the rest): a fixed-point map ``s ↦ F(s)``
    with residual ``g = F(s) − s``. With ``accelerate`` (a warm start, near
    the answer, where the bound set hardly changes and the map is nearly
    affine), Anderson acceleration (type II, :data:`AA_MEMORY` differences)
    moves ``s`` to the combination of the last images whose residuals'
    combination is smallest. Safeguard: a combination whose residual is more
    than :data:`AA_SAFEGUARD` times the previous point's is dropped for the
    previous point's plain image, and the memory restarts. Once ρ is
    rebalanced the iterations go on plain: the combinations' residuals are
    out of balance, and ρ would swing back and forth (seen on a small
    ill-conditioned problem: ρ between 2 and 8, every fourth combination
    dropped, where the plain iteration raises ρ to 64). The stopping test is
    the plain one, on the plain step from the current point, so the answer
    passes the same test.
    Returns the last ``Z, U, ρ`` and the number of iterations.
    """
    N, L = Z.shape
    diags = second_difference_gram(N)
    factors = {} if factors is None else factors

    def factor(rho: float) -> tuple[PentaFactor, np.ndarray]:
        """The W-step's factors for ``rho`` (:class:`~mocaptools.solve.banded.PentaFactor`) and ``ρV`` (its
        right-hand side in one product). The factors are computed once per ``rho`` and kept in ``factors``: the
        float64 finish reuses the float32 phase's (a factorisation costs two to three iterations)."""
        if rho not in factors:
            factors[rho] = PentaFactor(diags, h + rho)
        return factors[rho], np.ascontiguousarray(V * rho, dtype=dtype)

    fac, rV = factor(rho)
    Vt = np.ascontiguousarray(V.T * SMOOTH_RELAX, dtype=dtype)  # back from the eigenbasis, relaxed: X Vt = α·W
    RV = RV.astype(dtype)
    Z, U, los, his = (np.array(a, dtype=dtype) for a in (Z, U, los, his))
    scale = np.sqrt(N * L)
    # every step into preallocated buffers (fresh arrays of a window's size cost more than the arithmetic); the
    # eigen-components T are frame-major (N, L), as the banded solve reads and writes them in place
    T = np.empty((N, L), dtype=dtype)
    Wa, Zn, tmp = (np.empty((N, L), dtype=dtype) for _ in range(3))
    D = Z - U  # the W-step's input, kept up to date by each step
    sums = np.empty(6)
    m = AA_MEMORY if accelerate else 0
    # Anderson's memory: the last m + 1 images and the m differences of consecutive residuals, in rings (zeros
    # before use: the combinations read every row, with weight 0 on the unused ones)
    images = np.zeros((m + 1, N * L), dtype=dtype)
    diffs = np.zeros((m, N * L), dtype=dtype)
    gram = np.zeros((m, m))
    G, G_prev = np.empty(N * L, dtype=dtype), np.empty(N * L, dtype=dtype)
    f_slots: list[int] = []  # ring rows of the images, oldest first (consecutive iterations)
    d_slots: list[int] = []  # ring rows of the residual differences, oldest first
    accelerated = False  # the current point is an Anderson combination
    g_prev = np.inf
    it = -1
    for it in range(max_iter):
        np.matmul(D, rV, out=T)
        T += RV
        np.matmul(fac.solve(T), Vt, out=Wa)  # α·W, the W-step's answer relaxed (α = SMOOTH_RELAX)
        f = (f_slots[-1] + 1) % (m + 1) if f_slots else 0
        F = images[f].reshape(N, L)
        # in one pass: the image F(s) = U + α·W + (1 − α)·Z of s = Z + U, the plain step's Z (F's projection on
        # the box, Zn) and U, the next W-step's input, the fixed-point residual F(s) − s (G) and the norms
        relax_project(Wa, Z, U, F, Zn, D, G.reshape(N, L), los, his, SMOOTH_RELAX, bool(m), sums)
        p2, d2, wa2, zn2, u2, g2 = np.sqrt(sums)
        r_prim, r_dual = p2 / SMOOTH_RELAX, rho * d2
        if r_prim <= tol * (scale + max(wa2 / SMOOTH_RELAX, zn2)) and r_dual <= tol * (scale + rho * u2):
            Z = Zn
            break
        nxt = None  # the next point s when it is not the plain image F(s)
        if m:
            g_norm = float(g2)
            if accelerated and g_norm > AA_SAFEGUARD * g_prev:  # back to the previous point's plain image
                nxt = images[f_slots[-1]].reshape(N, L)
                f_slots, d_slots, accelerated = [], [], False
            else:
                if f_slots:
                    d = (d_slots[-1] + 1) % m if d_slots else 0
                    np.subtract(G, G_prev, out=diffs[d])
                    d_slots = (d_slots + [d])[-m:]
                    gram[d] = gram[:, d] = diffs @ diffs[d]
                f_slots = (f_slots + [f])[-(m + 1):]
                G, G_prev, g_prev = G_prev, G, g_norm
                A = gram[np.ix_(d_slots, d_slots)]
                accelerated = np.trace(A) > 0  # not when the residuals stopped changing (a float32 stall)
                if accelerated:
                    A[np.diag_indices_from(A)] += AA_REG * np.trace(A) / len(d_slots)
                    gamma = np.linalg.solve(A, (diffs @ G_prev)[d_slots].astype(np.float64))
                    alpha = np.zeros(m + 1)  # s = F_k − Σ γ_i (F_{i+1} − F_i) as weights of the images
                    alpha[f] = 1.0
                    for i, gi in enumerate(gamma):
                        alpha[f_slots[i + 1]] -= gi
                        alpha[f_slots[i]] += gi
                    nxt = np.matmul(alpha.astype(dtype), images, out=tmp.reshape(-1)).reshape(N, L)
        if nxt is None:
            Z, Zn = Zn, Z  # U and D are the plain step's already
        else:
            np.minimum(np.maximum(nxt, los, out=Z), his, out=Z)
            np.subtract(nxt, Z, out=U)
            np.subtract(Z, U, out=D)
        if it % 10 == 9 and (r_prim > 10 * r_dual or r_dual > 10 * r_prim):
            new = rho * 2.0 if r_prim > r_dual else rho / 2.0
            U *= rho / new
            np.subtract(Z, U, out=D)
            rho = new
            fac, rV = factor(rho)
            f_slots, d_slots, accelerated, m = [], [], False, 0
    return Z, U, rho, it + 1


def _dual_start(H, lam, R, W, Z, los, his, sc, rho: float) -> np.ndarray:
    """ADMM's scaled dual for a start ``W`` (box-feasible; ``Z = W / sc``): the bound multipliers it implies.

    At ADMM's fixed point the W-step's optimality gives ``U = −∇f(W)/ρ``
    (scaled coordinates) on the weights at a bound, 0 on the free ones. From
    a start near the answer (the previous solve of nearly the same markers)
    the bound multipliers are then nearly right at once, instead of being
    rebuilt from zero over tens of iterations (a fifth fewer iterations on a
    face take's last solve; from a rough start, such as the EM's clipped
    means, it costs iterations instead). Entries whose gradient points into
    the box (the bound would not hold) start at 0.
    """
    G = (_matvec(H, lam, W) - R) * sc
    low = (Z <= los) & (G > 0)
    up = (Z >= his) & (G < 0)
    return np.where(low | up, -G / rho, 0.0)


@single_blas
def smooth_box_qp(
    H: np.ndarray, R: np.ndarray, lam, lo=0.0, hi=1.0, *, W0: np.ndarray | None = None,
    tol: float = 1e-5, max_iter: int = 300, polish: int = 1, dual_start: bool = False,
) -> np.ndarray:
    """Solve ``min Σ_n (½w_nᵀH w_n − r_nᵀw_n) + ½ Σ_l λ_l ‖D₂ w_{:,l}‖², lo ≤ w ≤ hi``.

    ADMM (cheap iterations: L pentadiagonal solves) finds the bound set; then
    up to ``polish`` block-principal-pivoting steps with the exact banded
    solve of the free variables make the answer exact when they settle
    (otherwise the ADMM answer, feasible and within ``tol``, is returned).

    Parameters
    ----------
    H : array of shape (L, L)
        Symmetric positive definite, shared by all frames.
    R : array of shape (N, L)
    lam : float or array of shape (L,)
        Second-difference penalty per shape (≥ 0; zeros are floored at
        1e-9 of the largest, i.e. no smoothing to any measurable extent).
    lo, hi : float or array of shape (L,)
    W0 : array of shape (N, L), optional
        Starting point (e.g. the per-frame solution).
    dual_start : bool
        ``W0`` is the answer to nearly the same problem (a refit): ADMM's dual
        starts at the bound multipliers it implies, not at 0.

    Returns
    -------
    W : array of shape (N, L)
    """
    H, R = _system(H, R)
    N, L = R.shape
    if H.shape != (L, L):
        raise SolveError(f"smoothed solve needs one (L, L) normal matrix shared by all frames, got {H.shape}")
    lam = np.broadcast_to(np.asarray(lam, dtype=np.float64), (L,)).copy()
    if (lam < 0).any() or not np.isfinite(lam).all():
        raise SolveError("smoothing weights must be finite and >= 0")
    if N < 3 or not lam.any():
        return box_qp(H, R, lo, hi)
    lam = np.maximum(lam, 1e-9 * lam.max())
    lo, hi = _bounds(lo, hi, L)
    diags = second_difference_gram(N)
    if not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        W = np.empty((N, L))
        W.ravel()[:] = _banded_solver(H, lam, np.ones((N, L), dtype=bool), diags)(R.ravel())
        return W
    if W0 is None:
        W0 = box_qp(H, R, lo, hi)
    Z = _admm(H, lam, R, lo, hi, np.asarray(W0, dtype=np.float64), tol=tol, max_iter=max_iter, dual_start=dual_start)
    best, best_f = Z, _objective(H, lam, R, Z)
    tol_w, tol_g = _tolerances(H, R, lo, hi)
    state = _initial_state(Z, lo + tol_w, hi - tol_w)
    for _ in range(polish):
        W = _solve_free_banded(H, lam, R, state, lo, hi, diags)
        bad = _infeasible(state, W, _matvec(H, lam, W) - R, lo, hi, tol_w, tol_g)
        if not bad.any():
            return W
        Wc = np.clip(W, lo, hi)
        fc = _objective(H, lam, R, Wc)
        if fc < best_f:
            best, best_f = Wc, fc
        state = _swap(state, W, lo, hi, bad)
    return best


def _solve_free_banded(H, lam, R, state, lo, hi, diags) -> np.ndarray:
    """Exact minimiser over the free variables with the others at their bounds."""
    free = state == FREE
    Wb = _bound_values(state, lo, hi)
    if not free.any():
        return Wb
    W = Wb.copy()
    W[free] = _banded_solver(H, lam, free, diags)((R - _matvec(H, lam, Wb))[free])
    return W
