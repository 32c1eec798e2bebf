"""The `prior` solver on short takes: variants of its take-adapted prior, 8 cells in-process, the CLI's code path.

Issue 10 asks ``prior`` ≤ 0.08 mm vertex RMS at 0.1 mm jitter with K-means 30
markers on every actor and take. This script measures variants of the
prior's model on the cells that decide it: actor_A and actor_G × the CSV ROM
written by ``curves rom`` and the recorded ROM × the short take and the
performance (0.1 mm jitter; ``--mis`` adds the 0.1 mm + 1 mm misplacement
cells with the 2-s neutral stretch). Inputs (ROM files, layouts, simulated
takes) are those of ``bench_defaults.py`` in the same work folder (made when
absent); each take is solved by :func:`mocaptools.session.convert`, the code
``mocaptools solve`` runs, so the ``current`` row is the CLI's figure.

Variants (every setting chosen on the ROM, as the solver does; ``oracle``
is not a solver: the take's own Gaussian prior from its truth, a bound):

- ``current``; ``nu=X`` / ``iter=X``: the solver's own parameters
  ``prior_strength`` / ``em_iter``;
- ``kappa0``: the take's mean free of the ROM's (the normal-inverse-Wishart
  hyperprior's mean strength 0, the covariance's still ν);
- ``clip``: the EM's posterior means clipped to the bounds before each M-step;
- ``cv-iters``: ν and the EM iteration count (30 or 100) chosen together on
  the ROM's held-out blocks;
- ``gmmK``: the EM's hyperprior the moment-matched Gaussian of a K-component
  mixture fitted on the ROM (scikit-learn), weighted by the take's mean
  responsibilities (each frame's marker likelihood under each component).

    python benchmarks/bench_prior_short.py -o /tmp/bd current kappa0 clip cv-iters gmm8 nu=30 iter=100 oracle
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from pathlib import Path

import numpy as np

from _common import SHARED
from bench_defaults import NEUTRAL_SECONDS, prepare_actor, rom_path

ACTORS = ("actor_A", "actor_G")
ROMS = ("csv", "recorded")
TAKES = ("short_take", "performance")


@functools.cache
def _rig(actor: str):
    from mocaptools import io

    return io.read_rig(SHARED / "ict-facekit" / f"{actor}.glb")


def _variant_class(name: str):
    """A PriorLSQSolver subclass with one change to the take-adapted prior (see the module docstring)."""
    from mocaptools.solve.rigaware import PriorLSQSolver, _inv_spd

    class Variant(PriorLSQSolver):
        def _adapt_prior(self, B, obs, AtA, inv_s2):
            nu = self._strength()
            if not obs.all() or not np.isfinite(nu) or name == "cv-iters":
                return super()._adapt_prior(B, obs, AtA, inv_s2)
            lo, hi = self._check_bounds()
            mu0, cov0 = self.prior_mean_, self.prior_cov_
            mu, cov = mu0.copy(), cov0 + np.diag(np.broadcast_to((hi - lo) ** 2 / 12.0, mu0.shape))
            kappa = 0.0 if name == "kappa0" else nu
            N = B.shape[0]
            AtB = (B @ self.A_) * inv_s2
            for it in range(self.em_iter + 1):
                prec = _inv_spd(cov)
                Pc = _inv_spd(AtA + prec)
                M = (AtB + prec @ mu) @ Pc
                if it == self.em_iter:
                    break
                Mc = np.clip(M, lo, hi) if name == "clip" else M
                mu = (kappa * mu0 + Mc.sum(0)) / (kappa + N)
                dM, d0 = Mc - mu, mu - mu0
                cov = (nu * cov0 + kappa * np.outer(d0, d0) + dM.T @ dM + N * Pc) / (nu + N)
                cov = (cov + cov.T) / 2.0
            return mu, cov, M, Pc

        def _select_strength(self, Y, lo, hi):
            if name != "cv-iters":
                return super()._select_strength(Y, lo, hi)
            best = None
            for iters in (30, 100):
                self.em_iter = iters
                nu, scores = PriorLSQSolver._select_strength(self, Y, lo, hi)
                if best is None or scores[nu] < best[2]:
                    best = (nu, iters, scores[nu], scores)
            self.em_iter = best[1]
            return best[0], best[3]

    return Variant


def _gmm_hyperprior(solver, K: int, Y: np.ndarray):
    """Wrap ``solver._adapt_prior`` so that its hyperprior is the take's mixture of ROM components."""
    from sklearn.mixture import GaussianMixture

    g = GaussianMixture(K, covariance_type="full", reg_covar=1e-3, random_state=0).fit(Y)
    base = solver._adapt_prior

    def adapt(B, obs, AtA, inv_s2):
        A, Bf = solver.A_, B[obs.all(1)]
        ll = np.empty((Bf.shape[0], K))
        for k in range(K):
            c = np.linalg.cholesky(A @ g.covariances_[k] @ A.T + np.eye(A.shape[0]) / inv_s2)
            z = np.linalg.solve(c, (Bf - A @ g.means_[k]).T)
            ll[:, k] = -0.5 * (z * z).sum(0) - np.log(np.diag(c)).sum() + np.log(g.weights_[k])
        r = np.exp(ll - ll.max(1, keepdims=True))
        rk = (r / r.sum(1, keepdims=True)).mean(0)
        mu0 = rk @ g.means_
        D = g.means_ - mu0
        cov0 = np.einsum("k,kij->ij", rk, g.covariances_) + (D.T * rk) @ D
        keep = solver.prior_mean_, solver.prior_cov_
        solver.prior_mean_, solver.prior_cov_ = mu0, (cov0 + cov0.T) / 2.0
        try:
            return base(B, obs, AtA, inv_s2)
        finally:
            solver.prior_mean_, solver.prior_cov_ = keep

    solver._adapt_prior = adapt


def make_model(variant: str, actor: str, rom: str, out: Path, take_truth: np.ndarray | None = None):
    """The trained model of ``variant`` for one actor and ROM (K-means 30)."""
    from mocaptools import io
    from mocaptools.layout import Layout
    from mocaptools.solve.model import train_model
    from mocaptools.solve.prior import rom_prior

    rig = _rig(actor)
    p = rom_path(out / actor, rom)
    curves = io.read_curves(p)
    curves.meta.setdefault("source", str(p))
    curves = curves.conform(rig.shape_names, source=str(p))
    layout = Layout.load(out / actor / "kmeans30.json")
    params: dict = {}
    if variant.startswith("nu="):
        params["prior_strength"] = float(variant[3:])
    elif variant.startswith("iter="):
        params["em_iter"] = int(variant[5:])
    model = train_model(rig, layout, [curves], solver="prior", params=params)
    s = model.solver
    if variant in ("kappa0", "clip", "cv-iters"):
        v = _variant_class(variant)()
        v.__dict__.update(s.__dict__)
        v._set_prior(curves.weights)
        model.solver = v
    elif variant.startswith("gmm"):
        _gmm_hyperprior(s, int(variant[3:]), curves.weights)
    elif variant == "oracle":
        s.prior_mean_, s.prior_cov_ = rom_prior(take_truth)
        s.prior_strength_ = float("inf")
    return model


def cell(model, actor: str, take: str, cond: str, out: Path) -> float:
    """Vertex RMS (mm) of one take solved as ``mocaptools solve`` does."""
    from mocaptools import io
    from mocaptools.evaluate import vertex_rms_mm
    from mocaptools.session import SessionOptions, convert
    from mocaptools.session.model import SessionModel

    rig = _rig(actor)
    stem = f"kmeans_{take}_{cond}"
    truth = io.read_curves(out / actor / f"{stem}_truth.json")
    skip = int(round(NEUTRAL_SECONDS * truth.fps)) if "mis" in cond else 0
    s = convert(out / actor / f"{stem}.c3d", SessionModel.from_model(model, rig), options=SessionOptions(neutral_frames=skip))
    W = s.curves.conform(rig.shape_names).weights
    return vertex_rms_mm(rig, truth.weights[skip:], W[skip:])


def visibility(actor: str, out: Path, sigma_mm: float = 0.1, top: int = 5) -> str:
    """The shapes a layout sees worst: per-frame least-squares standard deviation of each weight at ``sigma_mm``."""
    from mocaptools.layout import Layout

    rig, parts = _rig(actor), []
    for lay in ("kmeans30", "greedy30"):
        _, D = Layout.load(out / actor / f"{lay}.json").point_rig(rig)
        A = D.reshape(D.shape[0], -1).T
        sd = np.sqrt(np.diag(np.linalg.inv(A.T @ A))) * sigma_mm / 1000.0
        parts.append((lay, sd))
    order = np.argsort(-parts[0][1])[:top]
    return f"{actor}, weight std of a per-frame fit at {sigma_mm:g} mm (K-means 30 / greedy 30): " + ", ".join(
        f"{rig.shape_names[i]} {parts[0][1][i]:.3f} / {parts[1][1][i]:.3f}" for i in order)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", type=Path, required=True, help="bench_defaults work folder (inputs made when absent)")
    ap.add_argument("variants", nargs="+")
    ap.add_argument("--mis", action="store_true", help="also the 0.1 mm + 1 mm misplacement cells")
    args = ap.parse_args()
    if not (SHARED / "README.md").exists():
        print(f"needs the real data at {SHARED}", file=sys.stderr)
        return 1
    from mocaptools import io
    from threadpoolctl import threadpool_limits

    conds = ("j0.1", "j0.1+mis1") if args.mis else ("j0.1",)
    for a in ACTORS:
        prepare_actor(a, args.out)
    for a in ACTORS:
        print(visibility(a, args.out))
    cols = [(a, r, t, c) for a in ACTORS for r in ROMS for t in TAKES for c in conds]
    print(f"{'variant':10} " + " ".join(f"{a[-1]}/{r[:3]}/{t[:5]}/{c:>9}" for a, r, t, c in cols) + "  CPU s")
    with threadpool_limits(1):
        for v in args.variants:
            t0 = time.process_time()
            vals = []
            for a in ACTORS:
                for r in ROMS:
                    models = {}
                    for t in TAKES:
                        truth = io.read_curves(args.out / a / f"kmeans_{t}_j0.1_truth.json").weights if v == "oracle" else None
                        key = t if v == "oracle" else None
                        if key not in models:
                            models[key] = make_model(v, a, r, args.out, truth)
                        vals += [cell(models[key], a, t, c, args.out) for c in conds]
            print(f"{v:10} " + " ".join(f"{x:21.4f}" for x in vals) + f"  {time.process_time() - t0:.0f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
