"""``mocaptools layout fit METHOD RIG...``: any registered layout method, plugins included.

:mod:`mocaptools.cli.layout` spells out the options of the built-in
methods. A method installed by a plugin has no command there; this module
gives every method one generic path, from the estimator's own signature:

- ``mocaptools layout fit METHOD RIG... -k N -o L.json [--rom CURVES] [-p KEY=VALUE ...]``;
- ``mocaptools layout METHOD RIG... ...`` (the same) for every registered
  method without a built-in command: the :class:`MethodGroup` below
  resolves unknown subcommand names through the registry.

:data:`layout` is the built-in group with these additions; mounting it is
the one hook: the ``layout`` entry point of ``mocaptools.commands`` pointing
at ``mocaptools.cli.layout_fit:layout`` instead of ``mocaptools.cli.layout:layout``.
"""

from __future__ import annotations

import inspect
from typing import Any

import click

from .. import registry
from ..errors import ConfigError, LayoutError
from . import layout as base
from . import options

GROUP = base.GROUP


def fit_method(method: str, rig_paths: tuple[str, ...], rom_paths: tuple[str, ...], n_markers: int, output: str,
               params: dict[str, Any], seed: int | None, mesh: str | None, mapping: str | None) -> None:
    """Build ``METHOD(n_markers, **params)`` from the registry, fit it, save its layout."""
    cls = registry.get(GROUP, method)
    sig = inspect.signature(cls)
    accepted = set(sig.parameters)
    unknown = sorted(set(params) - accepted)
    if unknown:
        raise ConfigError(f"layout method {method!r} has no parameter {unknown[0]!r} "
                          f"(it takes: {', '.join(p for p in sig.parameters if p != 'n_markers')})")
    if seed is not None and "random_state" in accepted:
        params = {"random_state": seed, **params}
    try:
        est = cls(n_markers=n_markers, **params)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"layout method {method!r}: {exc}") from None
    rigs = base._read_rigs(rig_paths, mesh)
    roms = base._read_roms(rom_paths, rigs, mapping) if rom_paths else None
    fit_sig = inspect.signature(est.fit).parameters
    with options.Progress(f"{method} layout") as progress:
        kwargs = {"progress": progress} if "progress" in fit_sig else {}
        try:
            est.fit(rigs if len(rigs) > 1 else rigs[0], None if roms is None else (roms if len(roms) > 1 else roms[0]),
                    **kwargs)
        except (TypeError, ValueError) as exc:
            raise LayoutError(f"layout method {method!r} failed on {', '.join(rig_paths)}: {exc}") from None
    lay = getattr(est, "layout_", None)
    if lay is None:
        raise LayoutError(f"layout method {method!r} set no layout_ after fit (not a mocaptools layout estimator)")
    lay.save(output, inputs=tuple(rig_paths) + tuple(rom_paths) + (mapping,))
    base._report(lay, rigs[0], output)


def _common(f: Any) -> Any:
    f = options.mapping(f)
    f = options.mesh(f)
    f = options.params(f)
    f = options.seed(f)
    f = options.output(f)
    f = click.option("-k", "--n-markers", type=click.IntRange(min=1), default=30, show_default=True,
                     help="Number of markers.")(f)
    f = click.option("--rom", "rom_paths", multiple=True, metavar="CURVES",
                     help="ROM weight curves (one per rig, or one for all); required by methods that learn from motion.")(f)
    f = click.argument("rig_paths", nargs=-1, required=True, metavar="RIG...", type=click.Path())(f)
    return f


def method_command(method: str) -> click.Command:
    """A generic subcommand for one registered method."""

    def run(rig_paths, rom_paths, n_markers, output, seed, params, mesh, mapping) -> None:
        fit_method(method, rig_paths, rom_paths, n_markers, output, params, seed,
                   mesh, mapping)

    try:
        doc = (registry.get(GROUP, method).__doc__ or "").strip().splitlines()[0]
    except (ConfigError, IndexError):
        doc = f"Layout method {method!r} (plugin)."
    run.__doc__ = f"{doc} Generic command: parameters with -p KEY=VALUE."
    return click.command(method)(_common(run))


@click.command("fit")
@click.argument("method")
@_common
def fit(method, rig_paths, rom_paths, n_markers, output, seed, params, mesh, mapping) -> None:
    """Fit any registered layout METHOD (see `mocaptools layout list`), plugins included."""
    fit_method(method, rig_paths, rom_paths, n_markers, output, params, seed, mesh,
               mapping)


class MethodGroup(click.Group):
    """The layout group: built-in commands, ``fit``, and a generic command for every other registered method."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(registry.names(GROUP)))

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        cmd = super().get_command(ctx, name)
        if cmd is None and name in registry.names(GROUP):
            cmd = method_command(name)
        return cmd


layout = MethodGroup(name="layout", commands={**base.layout.commands, "fit": fit}, help=base.layout.help)

__all__ = ["MethodGroup", "fit", "fit_method", "layout", "method_command"]
