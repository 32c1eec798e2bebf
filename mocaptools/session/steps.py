"""The per-chunk steps of a session (:mod:`~mocaptools.session`): head poses, the rig fill of
missing markers, neutral offsets, the robust solve and its pose refits, interpolation of what has no data."""

from __future__ import annotations

import functools
import warnings
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..linalg import finite_points, point_norms
from ..pose import weighted_kabsch
from .model import SessionModel
from ..capture.stabilise import refine_poses, rigid_poses

if TYPE_CHECKING:
    from .stream import SessionOptions

#: Tikhonov pull (relative to the mean diagonal) of the rig fit that predicts missing markers.
RIG_FIT_ALPHA = 1e-4
#: Frames that must share a pattern of seen markers for one shared normal matrix in the rig fill.
SHARED_PATTERN_FRAMES = 8
#: Robust reweightings of the fit on those stand-ins (the expression-aware refinement follows).
QUIET_TUKEY_STEPS = 3
#: Pose/expression alternations after the first solve (:func:`_pose_from_fit`).
POSE_REFITS = 2
#: Huber steps of the robust solve, threshold (robust scales) and smallest scale (metres).
ROBUST_STEPS, ROBUST_K, ROBUST_FLOOR_M = 3, 1.345, 0.5e-3
#: Pose refits re-solve only the frames whose correction moves a marker by more than this (metres): a tenth of the
#: least jitter of a marker capture (0.1 mm); on ICT takes the second refit moves markers by ~6 µm and changes
#: the vertex error by 0.0001 mm.
REFIT_TOL_M = 1e-5
#: ADMM tolerance (relative residuals) of the last solve of a chunk's refits (``model.fast(..., tol=)``), which
#: skips the smoothed solve's exact pivoting step (the banded factorisation of every free weight, more than half
#: that solve's time, and on a face take it seldom settles). On the ICT bench take (benchmarks/bench_capture.py,
#: 72,000 frames) it moves the weights by at most 4e-4 (a frame's vertices by at most 8e-4 mm RMS) and the
#: vertex RMS against the truth by 1e-7 mm, for 30 % less CPU time.
FINAL_TOL = 1e-5


def _rig_fill(inputs: np.ndarray, need: np.ndarray, seen: np.ndarray, model: SessionModel) -> tuple[np.ndarray, np.ndarray]:
    """Predict the ``need`` samples of ``inputs`` (n, K, 3) from a bounded fit of the input point rig to the ``seen`` ones.

    Frames that see the same markers share one normal matrix (a head band is
    predicted in every frame, gaps are rare): one bounded solve per common
    pattern, per-frame matrices for the rest. Returns the completed inputs
    and a mask of frames where nothing was seen.
    """
    from ..solve.qp import box_qp

    frames = np.flatnonzero(need.any(1))
    bad = np.zeros(inputs.shape[0], dtype=bool)
    if frames.size == 0:
        return inputs, bad
    D = model.input_deltas.reshape(model.input_deltas.shape[0], -1)  # (L, 3K)
    x0 = model.input_neutral.ravel()
    L = D.shape[0]
    alpha = RIG_FIT_ALPHA * np.trace(D @ D.T) / L
    Y = np.nan_to_num(inputs[frames].reshape(frames.size, -1) - x0) * np.repeat(seen[frames], 3, axis=1)
    W = np.empty((frames.size, L))
    patterns, which, counts = np.unique(seen[frames], axis=0, return_inverse=True, return_counts=True)
    which = which.ravel()
    rare = np.zeros(frames.size, dtype=bool)
    for p, pattern in enumerate(patterns):
        rows = np.flatnonzero(which == p)
        if counts[p] < SHARED_PATTERN_FRAMES:
            rare[rows] = True
            continue
        Dp = D * np.repeat(pattern, 3)
        W[rows] = box_qp(Dp @ D.T + alpha * np.eye(L), Y[rows] @ D.T, model.lo, model.hi)
    if rare.any():
        S = np.repeat(seen[frames[rare]], 3, axis=1).astype(np.float64)
        H = np.einsum("lj,fj,mj->flm", D, S, D) + alpha * np.eye(L)
        W[rare] = box_qp(H, Y[rare] @ D.T, model.lo, model.hi)
    pred = (W @ D + x0).reshape(frames.size, -1, 3)
    sub = inputs[frames]
    nf = need[frames]
    sub[nf] = pred[nf]
    inputs[frames] = sub
    bad[frames[~seen[frames].any(1)]] = True
    return inputs, bad


def neutral_offsets(X: np.ndarray, model: SessionModel, stable: np.ndarray | None, opts: "SessionOptions",
                    rate: float) -> np.ndarray:
    """Per-marker offsets (K, 3), head frame, of where frames ``X`` (held neutral) see the markers from the layout.

    Markers are never glued exactly where the layout puts them: subtracting
    these offsets from every frame makes the model see the markers where it
    was trained to (a neutral-frame calibration). Markers not seen get 0.
    """
    R, t, valid, _ = _head_poses(X, model.neutral, stable, opts.min_stable, _stand_ins(model, stable))
    S = np.matmul(X - t[:, None], R)
    if opts.refine_pose:
        rows = np.flatnonzero(valid & np.isfinite(S).all((1, 2)))
        if rows.size:
            E, d, _ = refine_poses(S[rows], model.pose_basis)
            S[rows] = np.matmul(S[rows] - d[:, None], E)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # markers never seen: NaN, then 0
        off = np.nanmedian(S - model.neutral, axis=0)
    off = np.where(np.isfinite(off), off, 0.0)
    return _without_rigid_part(off, model)


def _without_rigid_part(off: np.ndarray, model: SessionModel) -> np.ndarray:
    """Offsets less their best rigid fit over the skin markers.

    The head pose of the neutral frames comes from a few markers, so their
    misplacement tilts it and every offset carries that tilt. A rigid part is
    a change of head frame, which the later poses absorb (their reference is
    neutral + offsets); what is left is each marker's own offset, which is
    what :meth:`SessionModel.relocated` needs.
    """
    use = model.skin & (np.abs(off).sum(1) > 0)
    if use.sum() < 3:
        return off
    ref = model.neutral[use]
    R, t, ok = weighted_kabsch(ref, (ref + off[use])[None], np.ones((1, int(use.sum()))))
    if not ok[0]:
        return off
    placed = np.matmul(model.neutral + off - t[0], R[0])  # x ← Rᵀ(x − t), row-vector form
    return placed - model.neutral


def _lowpass(W: np.ndarray, rate: float, hz: float, order: int) -> np.ndarray:
    from scipy.signal import butter, sosfiltfilt

    sos = butter(order, hz, btype="low", fs=rate, output="sos")
    n = W.shape[0]
    padlen = min(3 * (2 * len(sos) + 1), n - 1)
    if n < 2:
        return W
    return sosfiltfilt(sos, W, axis=0, padlen=max(padlen, 0))


def _stand_ins(model: SessionModel, stable: np.ndarray | None) -> bool:
    """True when the head is fitted on the quiet stand-ins (fewer than 3 stabilisation markers among them)."""
    return stable is not None and not (stable & ~model.quiet).any() and int((stable & model.stable).sum()) < 3


def _head_poses(X: np.ndarray, ref: np.ndarray, stable: np.ndarray | None, min_stable: int,
                quiet: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame head poses: R, t (NaN without a fit), valid, fallback.

    The robust fit runs on the stabilisation markers' columns only (the
    other markers would only be carried along); frames that see fewer than
    ``min_stable`` of them are fitted on every visible marker. ``quiet``:
    the markers are the rig's quietest stand-ins (:attr:`SessionModel.quiet`),
    which barely move, so the fit starts from a plain one (O(K) per frame,
    not the O(K²) distance check) and reweights :data:`QUIET_TUKEY_STEPS` times.
    """
    every = np.ones(X.shape[1], dtype=bool)
    if stable is None:
        R, t, _, valid, fallback = rigid_poses(X, ref, every, min_markers=min_stable)
        return R, t, valid, fallback
    cols = np.flatnonzero(stable)
    if cols.size == 3:
        # three markers leave a robust reweighting nothing to reject: one plain fit (the pose refinement follows)
        Xs = X[:, cols]
        seen = finite_points(Xs)
        R, t, valid = weighted_kabsch(ref[cols], np.where(seen[..., None], Xs, 0.0), seen.astype(np.float64))
        R[~valid], t[~valid] = np.nan, np.nan
    else:
        fit = {"init": "plain", "tukey_steps": QUIET_TUKEY_STEPS} if quiet else {}
        R, t, _, valid, _ = rigid_poses(X[:, cols], ref[cols], every[cols], **fit)
    few = np.isfinite(X[:, cols, 0]).sum(1) < min_stable
    fallback = np.zeros(X.shape[0], dtype=bool)
    if few.any():
        R[few], t[few], _, valid[few], _ = rigid_poses(X[few], ref, every)
        fallback[few] = valid[few]
    return R, t, valid, fallback


def _huber_threshold(r: np.ndarray, seen: np.ndarray | None = None) -> np.ndarray:
    """Per-frame Huber threshold (n, 1) of marker residuals ``r`` (n, K): :data:`ROBUST_K` robust scales
    (1.4826 × the median of the ``seen`` ones), at least :data:`ROBUST_FLOOR_M`.

    A frame whose residuals are all within ``ROBUST_K · ROBUST_FLOOR_M`` (at 0.1 mm jitter: nearly all) has no
    marker over its threshold whatever its median, so it gets that floor without one: the Huber weights and the
    winsorised markers are the same, and the median (a partition of every frame) is taken of the others only.
    """
    low = ROBUST_K * ROBUST_FLOOR_M
    c = np.full((r.shape[0], 1), low)
    over = (r if seen is None else np.where(seen, r, 0.0)).max(1, initial=0.0) > low
    rows = np.flatnonzero(over)
    if rows.size:
        if seen is None:
            med = np.median(r[rows], axis=1, keepdims=True)
        else:  # the same median as nanmedian's of the seen ones, without its masked pass (2.5× slower) if all are
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # frames that see no skin marker: no scale, no change
                med = np.nanmedian(np.where(seen[rows], r[rows], np.nan), axis=1, keepdims=True)
        c[rows] = ROBUST_K * np.maximum(1.4826 * np.nan_to_num(med, nan=0.0), ROBUST_FLOOR_M)
    return c


def _pose_from_fit(inputs: np.ndarray, W: np.ndarray, model: SessionModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Head-pose correction ``(E, d)`` (row-vector form, ``x ← (x − d) E``) that moves the skin markers onto the solved face.

    The stabilisation fit (and its expression-projected refinement) sees the
    expression through unbounded, unregularised weights; the solved face
    (bounded, with the solver's prior) explains it better, so the rigid fit of
    the markers to it is a better pose: one step of alternating pose and
    expression, as in ICP. Also returns, per frame, the largest marker residual
    where every marker's Huber weight is 1 (the fit's weights are then the
    markers' rigidity alone), inf where it is not or the fit failed
    (:func:`_pose_refit_again`).
    """
    skin = slice(None) if model.skin.all() else model.skin  # all skin (the usual layout): no copies by mask
    D = model.deltas[:, skin]
    fit = (W @ D.reshape(D.shape[0], -1)).reshape(len(W), -1, 3) + model.neutral[skin]
    r = point_norms(inputs[:, skin] - fit)
    c = _huber_threshold(r)
    weights = np.minimum(1.0, c / np.maximum(r, 1e-12)) * model.rigidity[skin]  # Huber: a stray marker counts less
    Rk, tk, ok = weighted_kabsch(inputs[:, skin], fit, weights)
    E = np.swapaxes(Rk, 1, 2)
    d = -np.einsum("ni,nij->nj", tk, Rk)
    E[~ok], d[~ok] = np.eye(3), 0.0
    rmax = r.max(1, initial=0.0)
    return E, d, np.where(ok & (rmax <= ROBUST_K * ROBUST_FLOOR_M), rmax, np.inf)


def _pose_refit_again(inputs: np.ndarray, W: np.ndarray, model: SessionModel, idx: np.ndarray, last: tuple
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_pose_from_fit` of the frames ``idx`` after a refit, from the last one's where it must be the same.

    ``last``: that refit's fit ``(Ek, dk, rmax)``, the correction applied
    ``(Ea, da)`` (smoothed), each frame's largest coordinate move and which
    frames were solved again. A frame not solved again has the same solved
    face, and its markers were moved rigidly by at most √3 × that move each:
    if its residuals were all within the Huber threshold's floor and stay
    within it after the move, its weights are the same (the rigidity alone),
    and the best rigid fit of moved markers is the last one after the move,
    ``E = Eaᵀ Ek``, ``d = (dk − da) Ea``: the same answer as fitting again,
    to rounding, without the frame's solved face, residuals and Kabsch fit.
    """
    Ek, dk, rmax, Ea, da, move, solved = last
    bound = rmax + np.sqrt(3.0) * move  # the residuals after the move are at most this
    same = ~solved & (bound <= ROBUST_K * ROBUST_FLOOR_M * (1.0 - 1e-9))
    E, d, out = np.empty_like(Ek), np.empty_like(dk), np.full(len(Ek), np.inf)
    E[same] = np.matmul(np.swapaxes(Ea[same], 1, 2), Ek[same])
    d[same] = np.einsum("ni,nij->nj", dk[same] - da[same], Ea[same])
    out[same] = bound[same]
    again = np.flatnonzero(~same)
    if again.size:
        E[again], d[again], out[again] = _pose_from_fit(inputs[idx[again]], W[idx[again]], model)
    return E, d, out


def _pose_refits(model: SessionModel, use: np.ndarray, ok: np.ndarray, W: np.ndarray, cur: np.ndarray,
                 inputs: np.ndarray, S: np.ndarray, R: np.ndarray, t: np.ndarray, seen: np.ndarray,
                 quick: bool, smooth: bool = False) -> np.ndarray:
    """:data:`POSE_REFITS` alternations of pose (:func:`_pose_from_fit`) and expression, in place on ``inputs, S, R, t``.

    Each refit moves every frame's pose; only frames that moved a marker by
    more than :data:`REFIT_TOL_M` are solved again (started from their
    weights), the others are where the last solve put them. With ``quick``
    the refits' solves start from the last weights and stop a smoothing
    solver at its ADMM answer (``model.fast``); one more solve of the last
    winsorised markers, to the tighter :data:`FINAL_TOL`, gives the weights
    (for solvers that smooth or estimate per take: ``fast.final``). A later
    refit fits again only the frames whose fit may have changed
    (:func:`_pose_refit_again`).
    """
    final = quick and getattr(model.fast, "final", True)
    if final:  # the last solve's markers: only solvers that solve again at the end need them
        winsor = np.full_like(inputs, np.nan)
        winsor[ok] = cur
    idx = np.flatnonzero(use)
    rows = slice(None) if idx.size == len(use) else idx  # every frame (the usual case): views, not copies
    last = None
    for _ in range(POSE_REFITS):
        if not idx.size:
            break
        if last is None:
            Ek, dk, rmax = _pose_from_fit(inputs[rows], W[rows], model)
        else:
            Ek, dk, rmax = _pose_refit_again(inputs, W, model, idx, last)
        E, d = _smoothed_refit(R, t, idx, Ek, dk, model.neutral.mean(0)) if smooth else (Ek, dk)
        new = np.matmul(inputs[rows] - d[:, None], E)
        move = np.abs(new - inputs[rows]).max((1, 2))
        moved = move > REFIT_TOL_M
        if S is not inputs:  # the session passes one array for both when nothing was filled
            S[rows] = np.matmul(S[rows] - d[:, None], E)
        if final:
            winsor[rows] = np.matmul(winsor[rows] - d[:, None], E)
        inputs[rows] = new
        t[rows] = t[rows] + np.einsum("nij,nj->ni", R[rows], d)
        R[rows] = R[rows] @ E
        mv = idx[moved]
        last = (Ek, dk, rmax, E, d, move, moved)
        if not mv.size:
            break
        W[mv], cur_mv = _robust_predict(model, inputs[mv], seen[mv], quick=quick, W0=W[mv])
        if final:
            winsor[mv] = cur_mv
    if final:
        # the take's prior again, from the refitted poses: ADMM to FINAL_TOL, without the exact pivoting step
        W[ok] = model.fast(winsor[ok], W[ok], False, FINAL_TOL)[0]
    return W


def _robust_predict(model: SessionModel, inputs: np.ndarray, seen: np.ndarray, steps: int = ROBUST_STEPS, *,
                    quick: bool = False, W0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weights of complete ``inputs`` (n, K, 3), markers that stray from the solved rig pulled in (Huber IRLS).

    The model is a black box, so each step winsorises the observed markers
    instead of weighting them: a marker farther than ``HUBER_K`` robust
    scales from the rig at the current weights is moved onto that distance
    (Huber's pseudo-observations), and the weights are predicted again. A
    displaced or mislabelled marker then pulls like a marker at the
    threshold, not like one 10 mm away. Returns the weights and the
    winsorised inputs they were predicted from. ``quick``: solved with
    ``model.fast`` (not polished), started from ``W0``, then from the last
    step's weights. (Each solve estimates the take's noise and prior again:
    reusing the first solve's in the refits costs 0.003 mm on an ICT take.)
    """
    fast = model.fast if quick else None

    def predict(P: np.ndarray, guess: np.ndarray | None) -> np.ndarray:
        if fast is None:
            return np.asarray(model.predict(P), dtype=np.float64)
        return fast(P, guess, False)[0]

    W = predict(inputs, W0)
    if steps <= 0 or not seen.any() or not model.meta.get("rig_aware", True):
        return W, inputs  # a learned map's solved face is too rough to tell a stray marker (SOGP: 0.33 -> 0.72 mm with it)
    D = model.input_deltas.reshape(model.input_deltas.shape[0], -1)
    cur = inputs
    every = bool(seen.all())
    for _ in range(steps):
        fit = (np.clip(W, model.lo, model.hi) @ D).reshape(inputs.shape) + model.input_neutral
        r = point_norms(inputs - fit)
        c = _huber_threshold(r, None if every else seen)
        f = np.where(seen & (r > c), c / np.maximum(r, 1e-12), 1.0)
        if (f == 1.0).all():
            break
        cur = fit + f[..., None] * (inputs - fit)
        rows = np.flatnonzero((f < 1.0).any(1))
        W[rows] = predict(cur[rows], W[rows])
    return W, cur


def _interpolate_poses(R: np.ndarray, t: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fill frames without a pose: slerp / linear between the nearest fitted frames, held at the ends."""
    if valid.all():
        return R, t
    idx = np.flatnonzero(valid)
    frames = np.arange(R.shape[0])
    if idx.size == 1:
        return np.broadcast_to(R[idx[0]], R.shape).copy(), np.broadcast_to(t[idx[0]], t.shape).copy()
    q = np.clip(frames, idx[0], idx[-1]).astype(np.float64)
    rots = Slerp(idx.astype(np.float64), Rotation.from_matrix(R[idx]))(q).as_matrix()
    tt = np.stack([np.interp(frames, idx, t[idx, k]) for k in range(3)], axis=1)
    return rots, tt


def _interpolate_weights(W: np.ndarray, bad: np.ndarray) -> np.ndarray:
    if not bad.any():
        return W
    good = np.flatnonzero(~bad)
    frames = np.arange(W.shape[0])
    out = W.copy()
    for l in range(W.shape[1]):
        out[bad, l] = np.interp(frames[bad], good, W[good, l])
    return out


#: Smoothness weights that generalised cross-validation chooses among (on second differences, per frame²).
POSE_SMOOTHNESS = np.logspace(-6, 10, 161)
#: Fewer posed frames than this in a window: the poses are left as fitted (too few to cross-validate).
POSE_SMOOTH_MIN_FRAMES = 16


def gcv_smooth(Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each column of ``Y`` (n, m), evenly sampled, smoothed by a penalised least-squares fit; and the weights chosen.

    The fit minimises ``‖y − z‖² + s‖Δ²z‖²`` (a discrete cubic smoothing
    spline, Whittaker-Henderson; free ends: one banded solve). ``s`` is
    chosen per column from :data:`POSE_SMOOTHNESS` by generalised
    cross-validation on the column itself, ``n‖y − z‖² / (n − tr H)²``,
    scored for every weight at once in the cosine basis that diagonalises
    the penalty with reflecting ends (Garcia 2010, *Robust smoothing of
    gridded data*), the columns' end slopes taken out first (a reflected
    slope is a kink the score would read as noise): noise that is white
    from sample to sample is removed, motion is kept, whatever its speed
    (fast motion: ``s`` near 0).
    """
    from scipy.fft import dct
    from scipy.linalg import solveh_banded

    n, m = Y.shape
    if n < 3:
        return Y.copy(), np.zeros(m)
    C2 = dct(Y - _end_slopes(Y), type=2, norm="ortho", axis=0) ** 2
    loss, dof = _gcv_terms(n)
    score = n * (loss @ C2) / dof[:, None]
    best = POSE_SMOOTHNESS[score.argmin(0)]
    band = np.zeros((3, n))  # the penalty DᵀD (Δ² rows: 1, -2, 1) is five-banded, upper form
    for a, w in enumerate((1.0, -2.0, 1.0)):
        for b, v in enumerate((1.0, -2.0, 1.0)):
            if b >= a:  # DᵀD[i + a, i + b] += w v over the n - 2 rows i
                band[2 - (b - a), b : n - 2 + b] += w * v
    Z = np.empty_like(Y, dtype=np.float64)
    for s in np.unique(best):
        cols = best == s
        ab = s * band
        ab[2] += 1.0
        Z[:, cols] = solveh_banded(ab, Y[:, cols], check_finite=False)
    return Z, best


@functools.lru_cache(maxsize=1)
def _gcv_terms(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Of :func:`gcv_smooth` on ``n`` samples, per weight of :data:`POSE_SMOOTHNESS`: each cosine's squared loss
    ``(1 − G)²`` (k, n) and the squared residual degrees of freedom ``(n − tr H)²`` (k,). They depend on ``n`` only,
    and a session smooths windows of one length (three times each with the pose refits): computed once per length
    in a row (one kept: 11 MB for a window of 8,300 frames)."""
    eig = (2.0 - 2.0 * np.cos(np.pi * np.arange(n) / n)) ** 2
    G = 1.0 / (1.0 + POSE_SMOOTHNESS[:, None] * eig[None])  # (k, n): the smoother's gain per cosine
    loss, dof = (1.0 - G) ** 2, (n - G.sum(1)) ** 2
    loss.flags.writeable = dof.flags.writeable = False
    return loss, dof


def _end_slopes(Y: np.ndarray, w: int = 10) -> np.ndarray:
    """The cubic of zero value at both ends with each column's slope there (least squares over ``w`` samples)."""
    n = Y.shape[0]
    w = max(2, min(w, n // 4))
    x = np.arange(w) - 0.5 * (w - 1)

    def slope(part: np.ndarray) -> np.ndarray:
        return x @ (part - part.mean(0)) / (x @ x)

    L = n - 1.0
    t = (np.arange(n) / L)[:, None]
    return L * ((t**3 - 2 * t**2 + t) * slope(Y[:w]) + (t**3 - t**2) * slope(Y[-w:]))


def smooth_poses(R: np.ndarray, t: np.ndarray, valid: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Head poses (row form ``x_head = (x − t) R``) smoothed over time, per-frame fitting noise removed.

    A pose fitted on a few stabilisation markers per frame carries their
    jitter from frame to frame; the head itself moves smoothly. The rotation
    (a rotation vector about the window's mean rotation) and the path of
    ``centre`` (the head point the markers surround, so that rotation noise
    does not leak into the translation) are each smoothed by
    :func:`gcv_smooth`, whose smoothness is cross-validated on the poses
    themselves. Frames without a pose are bridged for the fit and stay NaN.
    """
    rows = np.flatnonzero(valid)
    if rows.size < POSE_SMOOTH_MIN_FRAMES:
        return R, t
    rot = Rotation.from_matrix(R[rows])
    ref = rot.mean()
    Y = np.c_[_quat_rotvec(_quat_product(ref.inv().as_quat(), rot.as_quat())),
              np.einsum("nij,j->ni", R[rows], centre) + t[rows]]
    span = np.arange(rows[0], rows[-1] + 1)
    if span.size > rows.size:
        Y = np.stack([np.interp(span, rows, Y[:, k]) for k in range(Y.shape[1])], axis=1)
    Z = gcv_smooth(Y)[0][rows - rows[0]]
    R_s, t_s = R.copy(), t.copy()
    R_s[rows] = Rotation.from_quat(_quat_product(ref.as_quat(), Rotation.from_rotvec(Z[:, :3]).as_quat())).as_matrix()
    t_s[rows] = Z[:, 3:] - R_s[rows] @ centre
    return R_s, t_s


def _quat_product(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton products ``p q`` of quaternions (..., 4), scalar last (scipy's order): what ``Rotation.__mul__``
    computes, by plain array arithmetic (scipy's is 20× slower on a window of poses)."""
    px, py, pz, pw = np.moveaxis(np.asarray(p), -1, 0)
    qx, qy, qz, qw = np.moveaxis(np.asarray(q), -1, 0)
    return np.stack([pw * qx + px * qw + py * qz - pz * qy, pw * qy + py * qw + pz * qx - px * qz,
                     pw * qz + pz * qw + px * qy - py * qx, pw * qw - px * qx - py * qy - pz * qz], axis=-1)


def _quat_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (n, 3) of unit quaternions (n, 4), scalar last: ``Rotation.from_quat(q).as_rotvec()``
    (the same formula: the quaternion with w ≥ 0, angle 2·atan2(|v|, w), a series near 0), 10× faster."""
    q = np.where(q[:, 3:] < 0, -q, q)
    v = q[:, :3]
    angle = 2.0 * np.arctan2(np.sqrt((v * v).sum(1)), q[:, 3])
    small = angle <= 1e-3
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(small, 2.0 + angle**2 / 12.0 + 7.0 * angle**4 / 2880.0, angle / np.sin(angle / 2.0))
    return scale[:, None] * v


def smoothing_correction(R: np.ndarray, t: np.ndarray, valid: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`smooth_poses` as a per-frame correction ``(E, d)`` (row form, ``x_head ← (x_head − d) E``; identity
    where there is no pose), the form the session applies to its head-frame markers."""
    R_s, t_s = smooth_poses(R, t, valid, centre)
    E = np.broadcast_to(np.eye(3), R.shape).copy()
    d = np.zeros_like(t)
    E[valid] = np.swapaxes(R[valid], 1, 2) @ R_s[valid]
    d[valid] = np.einsum("nji,nj->ni", R[valid], t_s[valid] - t[valid])
    return E, d


def _smoothed_refit(R: np.ndarray, t: np.ndarray, rows: np.ndarray, E: np.ndarray, d: np.ndarray,
                    centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A refit's per-frame correction ``(E, d)`` of the poses ``R[rows], t[rows]``, made so the corrected poses are smoothed."""
    valid = np.zeros(len(R), dtype=bool)
    valid[rows] = True
    R1, t1 = R.copy(), t.copy()
    R1[rows] = R[rows] @ E
    t1[rows] = t[rows] + np.einsum("nij,nj->ni", R[rows], d)
    E1, d1 = smoothing_correction(R1, t1, valid, centre)
    return E @ E1[rows], d + np.einsum("nij,nj->ni", E, d1[rows])
