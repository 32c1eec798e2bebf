"""The paper's findings against ours: paired block-bootstrap comparisons of cells and one verdict per finding."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .inputs import (
    MAN_SETS, NEAREST_MARKERS, NEGLIGIBLE_MM, N_BOOTSTRAP, PaperSettings, SAME_RATIO, STAR_SETS, derive_seed,
)
from .plan import Plan


# -- findings ---------------------------------------------------------------------------------------

#: The paper's qualitative findings, in its words.
PAPER_FINDINGS = {
    "star": "STAR sets (Fig. 4): no significant difference between the four state-of-the-art sets.",
    "man": "MAN sets (Fig. 6): the error decreases with the number of markers, with no significant gain "
           "beyond 35–40 markers.",
    "kmeans_training": "K-means (Fig. 7): trained on one actor or on three combined (B+C+D), the error curves "
                       "are the same.",
    "kmeans_minimum": "K-means (Fig. 7): the error decreases quickly with the number of markers and reaches a "
                      "minimum at about 30; more clusters do not give better results.",
    "kmeans_best": "K-means vs empirical (Fig. 8): the K-means sets from B+C+D always give better results than the "
                   "STAR and MAN sets, on all four actors.",
}


@dataclass(frozen=True)
class Comparison:
    """Vertex RMS of cell ``a`` against cell ``b``: ratio, 95 % bootstrap interval, verdict for ``a``."""

    ratio: float
    low: float
    high: float
    verdict: str  # "same", "lower" or "higher"


def compare(a: dict[str, Any], b: dict[str, Any], *, seed: int = 0) -> Comparison:
    """Is cell ``a`` lower, higher or the same as cell ``b`` (same actor, so the same test frames)?

    Same when both are negligible (≤ :data:`NEGLIGIBLE_MM`), when the ratio is within
    :data:`SAME_RATIO` of 1, or when the 95 % paired block-bootstrap
    interval of the ratio (blocks of :data:`BLOCK_SECONDS` of test frames,
    resampled together for both cells) contains 1.
    """
    ea, eb = float(a["metrics"]["vertex_rms_mm"]), float(b["metrics"]["vertex_rms_mm"])
    ratio = ea / eb if eb > 0 else (1.0 if ea == 0 else np.inf)
    if ea <= NEGLIGIBLE_MM and eb <= NEGLIGIBLE_MM:
        return Comparison(ratio, ratio, ratio, "same")
    sa = np.asarray(a["blocks"]["sq_sums_mm2"], dtype=np.float64)
    sb = np.asarray(b["blocks"]["sq_sums_mm2"], dtype=np.float64)
    lo = hi = ratio
    if sa.shape == sb.shape and sa.size > 1:
        rng = np.random.default_rng(derive_seed(seed, "bootstrap"))
        idx = rng.integers(0, sa.size, size=(N_BOOTSTRAP, sa.size))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.sqrt(sa[idx].sum(1) / sb[idx].sum(1))
        lo, hi = (float(v) for v in np.nanpercentile(r, [2.5, 97.5]))
    if 1 / (1 + SAME_RATIO) <= ratio <= 1 + SAME_RATIO or lo <= 1.0 <= hi:
        return Comparison(ratio, lo, hi, "same")
    return Comparison(ratio, lo, hi, "lower" if ratio < 1 else "higher")


@dataclass
class Finding:
    """Whether our numbers show one of the paper's findings, for one solver and jitter level."""

    key: str
    solver: str
    jitter_mm: float
    verdict: str  # "agrees", "partly", "differs" or "n/a"
    numbers: str
    details: list[str] = field(default_factory=list)


class _Cells:
    """Finished cells by (actor, layout id, solver, jitter); failed cells read as None."""

    def __init__(self, done: dict[tuple[str, str, str, float], dict[str, Any]], seed: int) -> None:
        self.done = done
        self.seed = seed

    def get(self, actor: str, layout_id: str, solver: str, jitter: float) -> dict[str, Any] | None:
        r = self.done.get((actor, layout_id, solver, jitter))
        return r if r is not None and "metrics" in r else None

    def rms(self, *key: Any) -> float:
        r = self.get(*key)
        return float(r["metrics"]["vertex_rms_mm"]) if r else float("nan")

    def compare(self, a: dict[str, Any], b: dict[str, Any]) -> Comparison:
        return compare(a, b, seed=self.seed)

    def note(self, a: dict[str, Any], b: dict[str, Any], details: list[str],
             text: Callable[[Comparison], str]) -> Comparison:
        """:meth:`compare`; a significant difference adds ``text(comparison)`` to ``details`` (the first 4 only)."""
        cmp = self.compare(a, b)
        if cmp.verdict != "same" and len(details) < 4:
            details.append(text(cmp))
        return cmp


def _mm(x: float) -> str:
    """An error in mm for tables: 3 significant decimals, negligible ones as ``<0.001``."""
    if not np.isfinite(x):
        return "—"
    if x < NEGLIGIBLE_MM:
        return f"<{NEGLIGIBLE_MM:g}"
    return f"{x:.3f}" if x >= 0.01 else f"{x:.4f}"


def _assess_star(c: _Cells, actors: list[str], s: str, j: float) -> Finding:
    ratios, sig, n_pairs, details = [], 0, 0, []
    for a in actors:
        got = [(n, c.get(a, f"{n}@{a}", s, j)) for n in STAR_SETS]
        got = [(n, r) for n, r in got if r is not None]
        if len(got) < 2:
            continue
        e = [float(r["metrics"]["vertex_rms_mm"]) for _, r in got]
        f = [max(x, NEGLIGIBLE_MM) for x in e]
        ratios.append(max(f) / min(f))
        for i in range(len(got)):
            for k in range(i + 1, len(got)):
                n_pairs += 1
                cmp = c.note(got[i][1], got[k][1], details,
                             lambda cmp: f"{got[i][0]} {_mm(e[i])} mm vs {got[k][0]} {_mm(e[k])} mm on {a} "
                                         f"(×{cmp.ratio:.2f}, 95 % CI {cmp.low:.2f}–{cmp.high:.2f})")
                sig += cmp.verdict != "same"
    if not ratios:
        return Finding("star", s, j, "n/a", "no STAR results")
    exact = all(r == 1.0 for r in ratios) and all(c.rms(a, f"{n}@{a}", s, j) <= NEGLIGIBLE_MM for a in actors for n in STAR_SETS)
    numbers = (f"every STAR set below {NEGLIGIBLE_MM:g} mm (solved exactly up to float rounding)" if exact else
               f"worst/best STAR set ×{min(ratios):.2f}–×{max(ratios):.2f} over actors; "
               f"{sig} of {n_pairs} pairs significantly different")
    return Finding("star", s, j, "agrees" if sig == 0 else "differs", numbers, details)


def _n_markers(name: str) -> int:
    from ..layout import empirical

    return empirical.definition(name).n_markers


def _assess_man(c: _Cells, actors: list[str], s: str, j: float) -> Finding:
    """MAN sets: the error falls with the count (no significant rise, largest set below smallest), and the
    last step (46 → 62, beyond 35–40 markers) gains nothing significant. Sets that failed on some actor are left out."""
    names = [n for n in sorted(MAN_SETS, key=_n_markers) if all(c.get(a, f"{n}@{a}", s, j) for a in actors)]
    left_out = [n for n in MAN_SETS if n not in names]
    if len(names) < 3:
        return Finding("man", s, j, "n/a", f"fewer than 3 MAN sets solved on every actor (failed: {', '.join(left_out)})")
    k = [_n_markers(n) for n in names]
    decrease_ok = plateau_ok = 0
    details: list[str] = []
    for a in actors:
        got = [c.get(a, f"{n}@{a}", s, j) for n in names]
        e = [float(r["metrics"]["vertex_rms_mm"]) for r in got]
        ups = [(names[i], names[i + 1]) for i in range(len(got) - 1) if c.compare(got[i + 1], got[i]).verdict == "higher"]
        overall = c.compare(got[-1], got[0]).verdict == "lower"
        if not ups and overall:
            decrease_ok += 1
        else:
            why = f"rises {', '.join(f'{x}→{y}' for x, y in ups)}" if ups else f"{names[-1]} not below {names[0]}"
            details.append(f"on {a}: {why} ({' / '.join(_mm(v) for v in e)} mm)")
        last = c.compare(got[-1], got[-2])
        if last.verdict != "lower":
            plateau_ok += 1
        else:
            details.append(f"on {a}: {names[-2]}→{names[-1]} still gains {100 * (1 - last.ratio):.0f} % "
                           f"(95 % CI {100 * (1 - last.high):.0f}–{100 * (1 - last.low):.0f} %)")
    n_act = len(actors)
    verdict = ("agrees" if decrease_ok == n_act and plateau_ok == n_act else
               "partly" if decrease_ok == n_act or plateau_ok == n_act else "differs")
    mean = [float(np.mean([c.rms(a, f"{n}@{a}", s, j) for a in actors])) for n in names]
    numbers = (f"mean over actors, {'/'.join(map(str, k))} markers: {' / '.join(_mm(v) for v in mean)} mm; "
               f"decreasing on {decrease_ok}/{n_act} actors, no significant gain from {k[-2]} to {k[-1]} on "
               f"{plateau_ok}/{n_act}")
    if left_out:
        numbers += f" ({', '.join(left_out)} failed with this solver)"
    return Finding("man", s, j, verdict, numbers, details[:4])


def _kmeans_id(k: int, trained_on: Sequence[str]) -> str:
    return f"kmeans{k}-{''.join(trained_on)}"


def _assess_training(c: _Cells, plan: Plan, counts: Sequence[int], s: str, j: float) -> Finding:
    if not plan.figure("fig7"):
        return Finding("kmeans_training", s, j, "n/a", "Fig. 7 not run (fewer than 3 actors)")
    actors = [a for a in dict.fromkeys(cp.actor for cp in plan.figure("fig7"))]
    ratios, same, n, details = [], 0, 0, []
    for a in actors:
        for k in counts:
            one, three = c.get(a, _kmeans_id(k, (a,)), s, j), c.get(a, _kmeans_id(k, plan.combined), s, j)
            if one is None or three is None:
                continue
            n += 1
            cmp = c.note(one, three, details,
                         lambda cmp: f"on {a}, {k} markers: one actor {_mm(float(one['metrics']['vertex_rms_mm']))} mm "
                                     f"vs combined {_mm(float(three['metrics']['vertex_rms_mm']))} mm (×{cmp.ratio:.2f})")
            ratios.append(cmp.ratio)
            same += cmp.verdict == "same"
    if not n:
        return Finding("kmeans_training", s, j, "n/a", "no K-means results")
    verdict = "agrees" if same == n else "partly" if same >= 0.75 * n else "differs"
    finite = [r for r in ratios if np.isfinite(r)]
    rng = f"×{min(finite):.2f}–×{max(finite):.2f}" if finite else "—"
    numbers = f"one-actor / combined ratio {rng}; the same at {same} of {n} (actor, marker count) points"
    return Finding("kmeans_training", s, j, verdict, numbers, details)


def _assess_minimum(c: _Cells, plan: Plan, actors: list[str], counts: Sequence[int], s: str, j: float) -> Finding:
    """K-means curves (Fig. 7's, else Fig. 8's): the error at ~30 markers is significantly below the smallest count,
    and no larger count is significantly below it. Counts that failed on a curve are left out."""
    if plan.figure("fig7"):
        curves = []
        for a in dict.fromkeys(cp.actor for cp in plan.figure("fig7")):
            curves += [(a, (a,)), (a, plan.combined)]
    else:
        curves = [(a, plan.combined) for a in actors]
    usable = [k for k in sorted(counts) if all(c.get(a, _kmeans_id(k, tr), s, j) for a, tr in curves)]
    if not usable:
        return Finding("kmeans_minimum", s, j, "n/a", "no K-means results")
    ref = min(usable, key=lambda k: (abs(k - 30), k))
    if ref == usable[-1] or ref == usable[0]:
        return Finding("kmeans_minimum", s, j, "n/a",
                       f"needs solved marker counts below and above 30 (solved: {', '.join(map(str, usable))})")
    rapid_ok = flat_ok = 0
    argmins, details = [], []
    for a, tr in curves:
        got = {k: c.get(a, _kmeans_id(k, tr), s, j) for k in usable}
        e = {k: float(r["metrics"]["vertex_rms_mm"]) for k, r in got.items()}
        argmins.append(min(e, key=lambda k: max(e[k], NEGLIGIBLE_MM)))  # the first count where it is negligible
        label = f"K-means_{'+'.join(tr)} on {a}"
        if c.compare(got[ref], got[usable[0]]).verdict == "lower":
            rapid_ok += 1
        else:
            details.append(f"{label}: {ref} markers not below {usable[0]} ({_mm(e[ref])} vs {_mm(e[usable[0]])} mm)")
        better = [k for k in usable if k > ref and c.compare(got[k], got[ref]).verdict == "lower"]
        if not better:
            flat_ok += 1
        else:
            details.append(f"{label}: {better[-1]} markers still {100 * (1 - e[better[-1]] / e[ref]):.0f} % below "
                           f"{ref} ({_mm(e[better[-1]])} vs {_mm(e[ref])} mm)")
    n = len(curves)
    verdict = "agrees" if rapid_ok == n and flat_ok == n else "partly" if flat_ok == n else "differs"
    mean = {k: float(np.mean([c.rms(a, _kmeans_id(k, tr), s, j) for a, tr in curves])) for k in usable}
    numbers = (f"mean over {n} curves at {'/'.join(map(str, usable))} markers: "
               f"{' / '.join(_mm(mean[k]) for k in usable)} mm; minimum at {', '.join(map(str, argmins))}; "
               f"{ref} significantly below {usable[0]} on {rapid_ok}/{n} curves, no significant gain beyond {ref} "
               f"on {flat_ok}/{n}")
    failed = [k for k in counts if k not in usable]
    if failed:
        numbers += f" ({', '.join(map(str, failed))} markers failed with this solver)"
    return Finding("kmeans_minimum", s, j, verdict, numbers, details[:4])


def _interpolated(c: _Cells, a: str, tr: Sequence[str], counts: Sequence[int], n: int, s: str, j: float
                  ) -> tuple[float, dict[str, Any] | None, str]:
    """K-means error at ``n`` markers: the cell itself, or log-linear interpolation of the sweep."""
    if n in counts:
        r = c.get(a, _kmeans_id(n, tr), s, j)
        return (float(r["metrics"]["vertex_rms_mm"]) if r else float("nan")), r, "exact"
    pts = [(k, c.rms(a, _kmeans_id(k, tr), s, j)) for k in sorted(counts)]
    pts = [(k, e) for k, e in pts if np.isfinite(e) and e > 0]
    if not pts:
        return float("nan"), None, "none"
    (k_lo, e_lo), (k_hi, e_hi) = pts[0], pts[-1]
    if n < k_lo or n > k_hi:
        k, e = (k_lo, e_lo) if n < k_lo else (k_hi, e_hi)
        return (e, None, f"nearest ({k})") if abs(n - k) <= NEAREST_MARKERS else (float("nan"), None, "none")
    for (k0, e0), (k1, e1) in zip(pts, pts[1:]):
        if k0 <= n <= k1:
            t = (n - k0) / (k1 - k0)
            return float(np.exp((1 - t) * np.log(e0) + t * np.log(e1))), None, "interpolated"
    return float("nan"), None, "none"


def _assess_best(c: _Cells, plan: Plan, actors: list[str], counts: Sequence[int], s: str, j: float) -> Finding:
    from ..layout import empirical

    better = same = worse = 0
    skipped: list[str] = []
    worst: list[tuple[float, str]] = []
    for a in actors:
        for name in STAR_SETS + MAN_SETS:
            r = c.get(a, f"{name}@{a}", s, j)
            if r is None:
                continue
            n = empirical.definition(name).n_markers
            e_km, r_km, how = _interpolated(c, a, plan.combined, counts, n, s, j)
            if not np.isfinite(e_km):
                if name not in skipped:
                    skipped.append(name)
                continue
            e = float(r["metrics"]["vertex_rms_mm"])
            if r_km is not None:
                v = c.compare(r_km, r).verdict
            elif e <= NEGLIGIBLE_MM and e_km <= NEGLIGIBLE_MM:
                v = "same"
            else:
                ratio = e_km / e if e > 0 else np.inf
                v = "same" if 1 / (1 + SAME_RATIO) <= ratio <= 1 + SAME_RATIO else ("lower" if ratio < 1 else "higher")
            if v == "lower":
                better += 1
            elif v == "same":
                same += 1
            else:
                worse += 1
                worst.append((e_km / e if e > 0 else np.inf,
                              f"{name} {_mm(e)} mm beats K-means{n}_{'+'.join(plan.combined)} {_mm(e_km)} mm on {a}"
                              + ("" if how == "exact" else f" (K-means {how})")))
    total = better + same + worse
    if not total:
        return Finding("kmeans_best", s, j, "n/a", "no results to compare")
    verdict = "agrees" if better == total else "partly" if worse == 0 else "differs"
    numbers = (f"K-means lower in {better}, the same in {same}, higher in {worse} of {total} "
               "(actor, STAR/MAN set) comparisons at equal marker count")
    if skipped:
        numbers += f"; not compared (outside the K-means counts {min(counts)}–{max(counts)}): {', '.join(skipped)}"
    worst.sort(key=lambda t: -t[0])
    return Finding("kmeans_best", s, j, verdict, numbers, [w for _, w in worst[:4]])


def assess(plan: Plan, done: dict[tuple[str, str, str, float], dict[str, Any]], settings: PaperSettings) -> list[Finding]:
    """Every finding of the paper, for every solver and jitter level."""
    c = _Cells(done, settings.seed)
    actors = list(dict.fromkeys(cp.actor for cp in plan.cells.values()))
    out = []
    for s in settings.solvers:
        for j in settings.jitters_mm:
            out += [_assess_star(c, actors, s, j), _assess_man(c, actors, s, j),
                    _assess_training(c, plan, settings.marker_counts, s, j),
                    _assess_minimum(c, plan, actors, settings.marker_counts, s, j),
                    _assess_best(c, plan, actors, settings.marker_counts, s, j)]
    return out


