"""``mocaptools layout``: make marker layouts (K-means, greedy, QR, empirical sets)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from .. import io, registry
from ..errors import LayoutError
from ..names import read_mapping
from . import options

GROUP = "mocaptools.layouts"


def _read_rigs(paths: tuple[str, ...], mesh: str | None) -> list[Any]:
    return [io.read_rig(p, **({"mesh": mesh} if mesh else {})) for p in paths]


def _read_roms(paths: tuple[str, ...], rigs: list[Any], mapping: str | None) -> list[Any]:
    """ROM curves conformed to each rig (one ROM per rig, or one ROM for all)."""
    if len(paths) not in (1, len(rigs)):
        raise LayoutError(f"{len(rigs)} rigs but {len(paths)} --rom files: give one ROM per rig, or one for all")
    table = read_mapping(mapping) if mapping else None
    curves = [io.read_curves(p) for p in paths]
    if len(curves) == 1:
        curves = curves * len(rigs)
        paths = paths * len(rigs)
    return [c.conform(r.shape_names, table, source=str(p)) for c, r, p in zip(curves, rigs, paths)]


def _exclude(values: tuple[str, ...]) -> tuple[str, ...] | None:
    """None: the method's default; ``--exclude none``: no zone."""
    if not values:
        return None
    return () if values == ("none",) else tuple(v for v in values if v != "none")


def _report(layout, rig, path: str) -> None:
    from scipy.spatial.distance import pdist

    P = layout.positions(rig)
    gap = f", closest pair {pdist(P).min() * 1e3:.1f} mm apart" if len(P) > 1 else ""
    n_stab = int(layout.stabilisation.sum())
    stab = f" ({n_stab} stabilisation)" if n_stab else ""
    click.echo(f"wrote {path}: {len(layout)} markers{stab} on {rig.name or 'rig'}{gap}")


def constraint_options(default_spacing: float | None) -> Callable:
    """--min-spacing-mm, --symmetric, --exclude, --stabilisation, --region, --move-threshold-mm."""
    from ..layout.constraints import STABILISATION_SITES

    def wrap(f: Callable) -> Callable:
        f = click.option("--move-threshold-mm", type=click.FloatRange(min=0), default=1.0, show_default=True,
                         help="Candidates are the vertices some shape moves more than this.")(f)
        f = click.option("--region", default="face", show_default=True, help="Rig region holding the candidate vertices.")(f)
        f = click.option("--stabilisation", multiple=True, type=click.Choice(list(STABILISATION_SITES)),
                         help="Required head-stabilisation site (repeat; counted in -k).")(f)
        f = click.option("--exclude", multiple=True, metavar="ZONE",
                         help="Exclusion zone: a rig region or eyelid_margin, inner_lips, nostrils, hairline "
                              "(repeat; 'none' for no zone).")(f)
        f = click.option("--symmetric", is_flag=True, help="Place left/right mirror pairs (and midline markers).")(f)
        f = click.option("--min-spacing-mm", type=click.FloatRange(min=0), default=default_spacing,
                         show_default=True, help="Minimum distance between two markers.")(f)
        return f

    return wrap


@click.group()
def layout() -> None:
    """Marker layouts: the paper's K-means, error-driven optimisers, empirical sets."""


@layout.command("kmeans")
@click.argument("rig_paths", nargs=-1, required=True, metavar="RIG...", type=click.Path())
@click.option("--rom", "rom_paths", multiple=True, required=True, metavar="CURVES",
              help="ROM weight curves (one per rig, or one for all); several actors are concatenated.")
@click.option("-k", "--n-markers", type=click.IntRange(min=1), default=30, show_default=True, help="Number of markers.")
@options.seed
@options.output
@click.option("--n-init", type=click.IntRange(min=1), default=1, show_default=True, help="Random initialisations.")
@click.option("--representative", type=click.Choice(["observability", "centroid"]), default="observability",
              show_default=True,
              help="Each cluster's marker vertex: the member with which the markers best recover the face "
                   "(A-optimal swaps within the cluster, rig only), or the vertex nearest the centroid "
                   "(the paper's exact rule).")
@constraint_options(None)
@options.mesh
@options.mapping
def kmeans(rig_paths, rom_paths, n_markers, seed, output, n_init, representative, min_spacing_mm, symmetric, exclude,
           stabilisation, region, move_threshold_mm, mesh, mapping) -> None:
    """K-means on the normalised ROM trajectories of the moving vertices (paper §6.1)."""
    rigs = _read_rigs(rig_paths, mesh)
    roms = _read_roms(rom_paths, rigs, mapping)
    cls = registry.get(GROUP, "kmeans")
    zones = _exclude(exclude)
    est = cls(n_markers, random_state=seed, move_threshold_mm=move_threshold_mm, region=region,
              min_spacing_mm=min_spacing_mm, symmetric=symmetric, exclude=zones or (),
              stabilisation=tuple(stabilisation), n_init=n_init, representative=representative)
    with options.Progress("K-means") as progress:
        est.fit(rigs if len(rigs) > 1 else rigs[0], roms if len(roms) > 1 else roms[0], progress=progress)
    est.layout_.save(output, inputs=tuple(rig_paths) + tuple(rom_paths) + (mapping,))
    _report(est.layout_, rigs[0], output)


def _optimiser(method: str) -> click.Command:
    from ..layout.constraints import DEFAULT_SPACING_MM

    @click.argument("rig_paths", nargs=-1, required=True, metavar="RIG...", type=click.Path())
    @click.option("--rom", "rom_paths", multiple=True, metavar="CURVES",
                  help="ROM weight curves (needed for --prior rom; recorded otherwise).")
    @click.option("-k", "--n-markers", type=click.IntRange(min=1), default=30, show_default=True, help="Number of markers.")
    @options.output
    @click.option("--prior", type=click.Choice(["identity", "rom"]), default="identity", show_default=True,
                  help="Weight prior: unit variance per shape, or the ROM's covariance.")
    @constraint_options(DEFAULT_SPACING_MM)
    @options.mesh
    @options.mapping
    def command(rig_paths, rom_paths, n_markers, output, prior, min_spacing_mm, symmetric, exclude,
                stabilisation, region, move_threshold_mm, mesh, mapping, **extra) -> None:
        rigs = _read_rigs(rig_paths, mesh)
        roms = _read_roms(rom_paths, rigs, mapping) if rom_paths else None
        cls = registry.get(GROUP, method)
        params: dict[str, Any] = dict(prior=prior, min_spacing_mm=min_spacing_mm, symmetric=symmetric,
                                      stabilisation=tuple(stabilisation), region=region,
                                      move_threshold_mm=move_threshold_mm, **extra)
        zones = _exclude(exclude)
        if zones is not None:
            params["exclude"] = zones
        est = cls(n_markers, **params)
        with options.Progress(f"{method} choice") as progress:
            est.fit(rigs if len(rigs) > 1 else rigs[0], None if roms is None else (roms if len(roms) > 1 else roms[0]),
                    progress=progress)
        est.layout_.save(output, inputs=tuple(rig_paths) + tuple(rom_paths) + (mapping,))
        _report(est.layout_, rigs[0], output)

    if method == "greedy":
        command = click.option("--alpha", type=click.FloatRange(min=0, min_open=True), default=0.1, show_default=True,
                               help="Tikhonov term of the normal matrix, mm².")(command)
        doc = "Greedy D-optimal choice of vertices (maximise log det of the regularised normal matrix)."
    else:
        doc = "Block-pivoted QR over vertices (x, y, z of a vertex together), PySensors-style."
    command.__doc__ = doc + " Markers at least --min-spacing-mm apart, outside the usual exclusion zones."
    return layout.command(method)(command)


greedy = _optimiser("greedy")
qr = _optimiser("qr")


@layout.command("empirical")
@click.argument("rig_path", metavar="RIG", type=click.Path())
@click.argument("name")
@options.output
@options.mesh
def empirical(rig_path, name, output, mesh) -> None:
    """Place an empirical layout NAME (mpeg4-53, facerobot35-like, ..., man15-like) from RIG's 68 landmarks."""
    from ..layout.empirical import place

    rig_path, name = options.rig_first("layout empirical", rig_path, name, "NAME")

    rig = _read_rigs((rig_path,), mesh)[0]
    out = place(name, rig)
    out.provenance["rig_file"] = rig_path
    out.save(output, inputs=(rig_path,))
    _report(out, rig, output)


@layout.command("list")
def list_layouts() -> None:
    """Layout methods (plugins included) and the bundled empirical sets."""
    from ..layout.empirical import definition, names

    click.echo("methods (mocaptools.layouts entry points):")
    for name in registry.names(GROUP):
        try:
            doc = (registry.get(GROUP, name).__doc__ or "").strip().splitlines()[0]
        except Exception as exc:  # a broken plugin is listed, not fatal
            doc = f"(broken: {exc})"
        click.echo(f"  {name:18s} {doc}")
    click.echo("empirical sets (mocaptools layout empirical NAME RIG -o L.json):")
    for name in names():
        d = definition(name)
        click.echo(f"  {name:18s} {d.n_markers:3d} markers, >= {d.min_spacing_mm:g} mm apart  {d.title}")


__all__ = ["layout"]
