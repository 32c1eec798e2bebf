"""Root click group; subcommands come from the ``mocaptools.commands`` entry points.

Built-in commands register exactly like third-party ones (rasterio's ``rio``
pattern). A command that fails to import becomes a stand-in that explains
itself, so one broken plugin never breaks the CLI.
"""

from __future__ import annotations

import os
import sys
from importlib.metadata import entry_points

import click

from .. import __version__
from ..errors import MocapError


class MocapGroup(click.Group):
    """A group that turns :class:`MocapError` into one line and exit code 1.

    Exit codes as rasterio's ``rio``: 2 for usage errors (click's own: a bad
    option or argument), 1 for bad data or a failed run, 130 when interrupted.
    Commands from entry points (:meth:`add_entry_points`) are imported when
    first asked for: ``solve`` does not import what ``paper`` needs (start-up
    0.3 s instead of 0.8 s).
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.lazy: dict = {}  # command name → entry point not imported yet

    def add_entry_points(self, eps) -> None:
        self.lazy.update((ep.name, ep) for ep in eps)

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(self.lazy))

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        ep = self.lazy.pop(name, None)
        if ep is not None:
            try:
                self.add_command(ep.load(), name)
            except Exception as exc:  # a broken plugin must not break the CLI
                self.add_command(_broken_command(name, exc), name)
        return super().get_command(ctx, name)

    def invoke(self, ctx: click.Context):
        _exit_on_sigterm()
        _keep_freed_memory()
        try:
            return super().invoke(ctx)
        except MocapError as exc:
            click.echo(f"Error: {exc}", err=True)
            ctx.exit(1)
        except KeyboardInterrupt:
            click.echo("Interrupted: finished results were kept.", err=True)
            ctx.exit(130)


def _exit_on_sigterm() -> None:
    """SIGTERM (``timeout``, ``kill``, a scheduler) unwinds like Ctrl-C: temporary files removed, exit 143."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))


#: glibc's malloc here: arrays up to this size come from the heap, and this much free memory at its top is kept.
MALLOC_MMAP_BYTES, MALLOC_TRIM_BYTES = 64 << 20, 256 << 20


def _keep_freed_memory() -> None:
    """Let glibc's malloc reuse the memory of freed large arrays instead of handing it back and faulting it in again.

    By default glibc maps an array over its threshold (which grows to at most
    32 MB) with ``mmap`` and unmaps it when freed, and trims the heap's free
    top: every window of a session then allocates its arrays afresh, a page
    fault each 4 kB (a few µs each in a virtual machine). On a 10-minute take
    that was 200,000 to 430,000 faults and 1 to 2 s of system time; with a
    64 MB threshold and 256 MB kept, 120,000 to 170,000, for 15 to 115 MB more
    peak memory (docs/measurements.md). Left alone when the user tunes malloc
    (``MALLOC_*`` or ``GLIBC_TUNABLES``), and off glibc. The trim threshold is
    set only once the map threshold is: setting either one turns off the
    threshold's growth, and a 128 kB threshold would fault far more.
    """
    if not sys.platform.startswith("linux") or any(k.startswith("MALLOC_") or k == "GLIBC_TUNABLES" for k in os.environ):
        return
    import ctypes

    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    if mallopt(M_MMAP_THRESHOLD, MALLOC_MMAP_BYTES) == 1:
        mallopt(M_TRIM_THRESHOLD, MALLOC_TRIM_BYTES)


def _broken_command(name: str, exc: BaseException) -> click.Command:
    @click.command(name, help=f"(broken plugin: {exc})", context_settings={"ignore_unknown_options": True})
    @click.argument("args", nargs=-1)
    def broken(args):
        raise click.ClickException(f"command {name!r} failed to load: {type(exc).__name__}: {exc}")

    return broken


@click.group(cls=MocapGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="mocaptools")
def cli() -> None:
    """Facial motion capture: marker layouts, capture, solving and evaluation.

    Data flows rig → curves → layout → capture → solve → evaluate.
    Exit codes: 0 done, 1 bad data or a failed run (one line naming the
    file and the problem), 2 usage error (bad option), 130 interrupted.
    """


cli.add_entry_points(entry_points(group="mocaptools.commands"))


def main() -> None:  # pragma: no cover - console entry
    sys.exit(cli())
