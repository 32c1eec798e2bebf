"""The cells of Figs. 4, 6, 7 and 8 (deduplicated) and their layouts, fitted or placed once and cached."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..errors import LayoutError
from .inputs import Inputs, MAN_SETS, PaperSettings, Progress, STAR_SETS, _hash, load_rig, load_rom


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

    def path(self, root: Path) -> Path:
        return root / "cells" / self.actor / self.layout.id / f"{self.solver}_j{self.jitter_mm:g}.json"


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


# -- layouts -----------------------------------------------------------------------------------------


def _definitions_hash() -> str:
    from ..layout.empirical import DATA

    return _hash({p.name: p.read_text(encoding="utf-8") for p in sorted(DATA.glob("*.toml"))})


def layout_signature(lp: LayoutPlan, inputs: Inputs, settings: PaperSettings) -> str:
    """Hash of everything that determines a layout."""
    by = {a.label: a for a in inputs.actors}
    if lp.group == "K-means":
        return _hash({"method": "kmeans", "k": lp.n_markers, "seed": settings.seed,
                      "trained_on": [(by[a].rig.fingerprint, by[a].rom.fingerprint) for a in lp.trained_on]})
    return _hash({"method": "empirical", "name": lp.name, "rig": by[lp.placed_on].rig.fingerprint,
                  "definitions": _definitions_hash()})


def build_layouts(plan: Plan, inputs: Inputs, settings: PaperSettings, root: Path,
                  progress: Progress | None = None) -> dict[str, Any]:
    """Every planned layout, fitted or placed once and cached in ``root/layouts/ID.json``."""
    from ..layout import empirical
    from ..layout.core import Layout
    from ..layout.kmeans import KMeansLayout
    from ..files import read_result

    by = {a.label: a for a in inputs.actors}
    out: dict[str, Any] = {}
    todo = list(plan.layouts.values())
    for i, lp in enumerate(todo):
        if progress:
            progress("layouts", i, len(todo))
        path = root / "layouts" / f"{lp.id}.json"
        sig = layout_signature(lp, inputs, settings)
        data = read_result(path)
        if data is not None and data.get("paper", {}).get("signature") == sig:
            out[lp.id] = Layout.from_dict(data, source=str(path))
            continue
        if lp.group == "K-means":
            actors = [by[a] for a in lp.trained_on]
            rigs = [load_rig(a.rig, settings) for a in actors]
            roms = [load_rom(a, r, settings) for a, r in zip(actors, rigs)]
            layout = KMeansLayout(lp.n_markers, random_state=settings.seed).fit(rigs, roms).layout_
            layout.name = lp.label
        else:
            rig = load_rig(by[lp.placed_on].rig, settings)
            layout = empirical.place(lp.name, rig, check_spacing=False)
            try:
                empirical.check_layout_spacing(layout, rig, empirical.definition(lp.name).min_spacing_mm)
            except LayoutError as exc:
                layout.provenance["spacing_warning"] = str(exc)
        layout.save(path, extra={"paper": {"signature": sig, "plan": asdict(lp)}})
        out[lp.id] = layout
    if progress:
        progress("layouts", len(todo), len(todo))
    for lid, layout in out.items():
        warn = layout.provenance.get("spacing_warning")
        if warn:
            plan.notes.append(f"actor {plan.layouts[lid].placed_on}: {warn} (placed anyway: the experiment puts "
                              "markers on the skin whatever their spacing).")
    return out


