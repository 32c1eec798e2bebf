"""The cells of Figs. 4, 6, 7 and 8 (deduplicated) and their layouts: what the findings and the report read."""

from __future__ import annotations

from dataclasses import dataclass, field

from .inputs import Inputs, MAN_SETS, PaperSettings, STAR_SETS


# -- the plan ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LayoutPlan:
    """One layout of the experiments.

    ``placed_on`` is the actor an empirical set is placed on (its id then
    ends in ``@ACTOR``); K-means layouts are fitted on ``trained_on`` and used
    on every actor.
    """

    id: str
    group: str  # "STAR", "MAN" or "K-means"
    name: str
    n_markers: int
    trained_on: tuple[str, ...] = ()
    placed_on: str | None = None

    @property
    def label(self) -> str:
        if self.group == "K-means":
            return f"K-means{self.n_markers}_{'+'.join(self.trained_on)}"
        return self.name


@dataclass(frozen=True)
class CellPlan:
    """One (actor, layout, solver, jitter) and the figures it appears in."""

    actor: str
    layout: LayoutPlan
    solver: str
    jitter_mm: float
    figures: tuple[str, ...]

    @property
    def key(self) -> tuple[str, str, str, float]:
        return (self.actor, self.layout.id, self.solver, self.jitter_mm)


@dataclass
class Plan:
    """Every cell of every figure, and why a figure was left out."""

    cells: dict[tuple[str, str, str, float], CellPlan]
    layouts: dict[str, LayoutPlan]
    combined: tuple[str, ...]
    notes: list[str] = field(default_factory=list)

    def figure(self, fig: str) -> list[CellPlan]:
        return [c for c in self.cells.values() if fig in c.figures]


def make_plan(inputs: Inputs, settings: PaperSettings) -> Plan:
    """The cells of Figs. 4, 6, 7 and 8 (deduplicated) for these actors and settings."""
    from ..layout import empirical

    labels = [a.label for a in inputs.actors]
    combined = tuple(labels[1:]) if len(labels) >= 2 else tuple(labels[:1])
    sizes = {n: empirical.definition(n).n_markers for n in STAR_SETS + MAN_SETS}
    layouts: dict[str, LayoutPlan] = {}
    cells: dict[tuple[str, str, str, float], CellPlan] = {}
    notes: list[str] = []

    def empirical_plan(group: str, name: str, actor: str) -> LayoutPlan:
        lp = LayoutPlan(f"{name}@{actor}", group, name, sizes[name], (), actor)
        return layouts.setdefault(lp.id, lp)

    def kmeans_plan(k: int, trained_on: tuple[str, ...]) -> LayoutPlan:
        lp = LayoutPlan(f"kmeans{k}-{''.join(trained_on)}", "K-means", f"kmeans{k}", k, trained_on)
        return layouts.setdefault(lp.id, lp)

    def add(fig: str, actor: str, lp: LayoutPlan) -> None:
        for s in settings.solvers:
            for j in settings.jitters_mm:
                key = (actor, lp.id, s, j)
                old = cells.get(key)
                figs = (old.figures if old else ()) + ((fig,) if not old or fig not in old.figures else ())
                cells[key] = CellPlan(actor, lp, s, j, figs)

    for a in labels:
        for name in STAR_SETS:
            add("fig4", a, empirical_plan("STAR", name, a))
    for a in labels:
        for name in MAN_SETS:
            add("fig6", a, empirical_plan("MAN", name, a))
    if len(labels) >= 3:
        for a in labels[:2]:
            for k in settings.marker_counts:
                add("fig7", a, kmeans_plan(k, (a,)))
                add("fig7", a, kmeans_plan(k, combined))
    else:
        notes.append(f"Fig. 7 skipped: it compares K-means trained on one actor with K-means trained on several combined "
                     f"(the paper's B+C+D), which needs at least 3 actors; {len(labels)} given.")
    for a in labels:
        for name in STAR_SETS + MAN_SETS:
            add("fig8", a, empirical_plan("STAR" if name in STAR_SETS else "MAN", name, a))
        for k in settings.marker_counts:
            add("fig8", a, kmeans_plan(k, combined))
    return Plan(cells, layouts, combined, notes)
